"""numba for the fast engine, with its compiled kernels cached under a key of their sources.

numba caches a compiled function on disk and checks only that function's own file when
it loads it again: a kernel that calls the law from another file would run the old law
after the law changed, and a constant it takes from another module (numba compiles a
global's value in) would keep its old value. So every kernel of the fast engine is
cached in one directory named by a digest of their source files and of the modules
they take constants from, and any change to any of them compiles them all anew.
`NUMBA_CACHE_DIR`, if set, is where those directories go.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba

_ROOT = Path(__file__).resolve().parents[1]
KERNEL_SOURCES = (
    "agents/fastlaw.py",
    "agents/fasttable.py",
    "agents/prefetch.py",
    "world/fastsim.py",
    "world/fastchannel.py",
    "world/fastevents.py",
    # the modules whose constants the kernels compile in (numba freezes a global's value)
    "agents/law.py",
    "agents/neighbours.py",
    "agents/state.py",
    "world/channel.py",
    "world/eventsim.py",
    "world/asyncworld.py",
)


def _digest() -> str:
    h = hashlib.sha256(numba.__version__.encode())
    for name in KERNEL_SOURCES:
        path = _ROOT / name
        if path.exists():
            h.update(name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def _cache_dir() -> Path:
    base = os.environ.get("NUMBA_CACHE_DIR") or os.environ.get("XDG_CACHE_HOME")
    root = Path(base) if base else Path.home() / ".cache"
    return root / "zenform" / f"kernels-{_digest()}"


numba.config.CACHE_DIR = str(_cache_dir())
njit = numba.njit


def njit_borrowing(**options: object) -> Callable[[Callable[..., Any]], Any]:
    """`njit` without numba's reference counting, for a helper that allocates nothing.

    numba counts references to the arrays a compiled function is passed; where it cannot
    prove the counts balance (a helper with several exits) it leaves an atomic increment
    and decrement per array and call. An atomic operation is a full memory barrier on
    x86: each waits for every store still in flight, and at a thousand robots the
    kernels' stores miss the cache. A helper called from a kernel that holds its arrays
    needs no counts of its own: it only borrows them. It may not allocate (no new
    arrays, no typed containers): numba refuses to compile one that does.
    """
    return numba.njit(_nrt=False, **options)
