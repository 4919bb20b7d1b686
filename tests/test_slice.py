"""agents.slice: the loop's thread gets a short slice, and keeps its policy and nice."""

from __future__ import annotations

import os
import re
import threading
from pathlib import Path

import pytest

from zenform.agents.slice import SLICE_NS, request_short_slice


def _in_a_thread() -> tuple[bool, int, int, str]:
    """Ask in a thread of its own (the test's thread keeps its slice): granted, nice, policy."""
    got: list[tuple[bool, int, int, str]] = []

    def ask() -> None:
        before = os.getpriority(os.PRIO_PROCESS, 0)
        granted = request_short_slice()
        sched = Path("/proc/thread-self/sched")
        text = sched.read_text() if sched.exists() else ""
        assert os.getpriority(os.PRIO_PROCESS, 0) == before  # its nice is kept
        got.append((granted, before, os.sched_getscheduler(0), text))

    thread = threading.Thread(target=ask)
    thread.start()
    thread.join()
    return got[0]


def test_a_granted_slice_is_the_short_one_and_the_thread_stays_fair() -> None:
    granted, _, policy, sched = _in_a_thread()
    if not granted:
        pytest.skip("this kernel or platform does not take a custom slice")
    assert policy == os.SCHED_OTHER
    m = re.search(r"se\.slice\s*:\s*(\d+)", sched)
    if m is None:
        pytest.skip("no se.slice in /proc/thread-self/sched")
    assert int(m[1]) == SLICE_NS
