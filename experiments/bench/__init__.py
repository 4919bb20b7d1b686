"""Benchmarks: scripts that print their figures (not tests)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def tree_env(tree: Path) -> dict[str, str]:
    """The environment of a process that imports `zenform` from the checkout at `tree`.

    The installed zenform maps the name to this checkout; a directory on PYTHONPATH that
    holds a link named ``zenform`` to `tree` comes first, so the process runs `tree`'s
    code (checkouts from before 2026-12-25, whose packages were top-level, also find
    theirs through the working directory, which the callers set to `tree`).
    """
    links = Path(tempfile.mkdtemp(prefix="zenform-tree-"))
    (links / "zenform").symlink_to(tree.resolve(), target_is_directory=True)
    return {**os.environ, "PYTHONPATH": f"{links}{os.pathsep}{tree}"}
