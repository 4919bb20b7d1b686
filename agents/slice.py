"""Ask Linux for a short scheduling slice for the calling thread (EEVDF, kernel >= 6.12).

A robot's loop sleeps until its sample, then needs the CPU for well under a
millisecond. Linux's fair scheduler (EEVDF) gives each thread a virtual deadline one
slice after it becomes eligible; a thread that asks for a shorter slice than the
default (≈ 0.7-3 ms, more with more CPUs) has an earlier deadline when it wakes and
preempts a thread with a longer one at once, instead of waiting for it to use up its
slice. The CPU share is unchanged: weights (nice) decide that, not slices. Threads
the caller starts afterwards inherit the slice (an agent's Zenoh threads do). This is
`sched_setattr(2)` with `sched_runtime` set and the policy left at SCHED_OTHER, which
needs no privilege; the kernel clamps it to [0.1, 100] ms.

Elsewhere (another OS, an older kernel, a seccomp filter) the call fails and nothing
changes: the robot runs as before.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

SLICE_NS = 100_000  # the shortest slice the kernel grants (0.1 ms): the loop's work is ~0.5 ms
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}  # syscall numbers


class _SchedAttr(ctypes.Structure):
    _fields_ = [  # struct sched_attr (include/uapi/linux/sched/types.h)
        ("size", ctypes.c_uint32),
        ("sched_policy", ctypes.c_uint32),
        ("sched_flags", ctypes.c_uint64),
        ("sched_nice", ctypes.c_int32),
        ("sched_priority", ctypes.c_uint32),
        ("sched_runtime", ctypes.c_uint64),
        ("sched_deadline", ctypes.c_uint64),
        ("sched_period", ctypes.c_uint64),
        ("sched_util_min", ctypes.c_uint32),
        ("sched_util_max", ctypes.c_uint32),
    ]


FAIR_POLICIES = (0, 3)  # SCHED_OTHER, SCHED_BATCH: what EEVDF schedules with slices


def request_short_slice(slice_ns: int = SLICE_NS) -> bool:
    """Ask for a `slice_ns` ns slice for the calling thread; whether Linux took it."""
    number = _SCHED_SETATTR.get(platform.machine())
    if not sys.platform.startswith("linux") or number is None:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return False
    policy = os.sched_getscheduler(0)
    if policy not in FAIR_POLICIES:
        return False  # a real-time or idle thread: not ours to change
    attr = _SchedAttr(
        size=ctypes.sizeof(_SchedAttr),
        sched_policy=policy,
        sched_nice=os.getpriority(os.PRIO_PROCESS, 0),  # the thread's nice, kept as it is
        sched_runtime=slice_ns,
    )
    return libc.syscall(number, 0, ctypes.byref(attr), 0) == 0
