"""Ctrl-C and compiled code: a signal that comes while a kernel runs waits until it returns.

Python raises KeyboardInterrupt where its handler happens to run; inside a numba kernel
that is a callback of the kernel's own, and the exception comes out as a SystemError
instead. Blocking SIGINT and SIGTERM around each kernel call keeps the signal pending
until the kernel is done, so it is raised in plain Python code, between steps, where
the simulators stop and keep what they did.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

_HELD = {signal.SIGINT, signal.SIGTERM}


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back from this thread for the duration of the block."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
