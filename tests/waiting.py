"""Waiting in tests: poll until a deadline (never a fixed sleep), and whether a pid lives."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

POLL = 0.05  # s between polls: an interval, not a wait for an event

T = TypeVar("T")


def alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rindex(")") + 2] != "Z"


def wait_for(predicate: Callable[[], T], timeout: float, what: str) -> T:
    """The first truthy value of `predicate`, polled until `timeout` s (else AssertionError)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(POLL)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
