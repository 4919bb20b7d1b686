"""A live one-line progress display on a terminal; silent when output is not a terminal."""

from __future__ import annotations

import sys
import time
from typing import TextIO

REFRESH = 0.2  # s of wall time between redraws


class Progress:
    """Redraws one status line in place on a terminal.

    Args:
        stream: where to draw (default stderr).
        enabled: draw at all; default: only when `stream` is a terminal.
    """

    def __init__(self, stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self._last = 0.0
        self._width = 0

    def update(self, text: str, force: bool = False) -> None:
        """Show `text` if the last redraw is older than REFRESH (or `force`)."""
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < REFRESH:
            return
        self._last = now
        pad = max(0, self._width - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._width = len(text)

    def close(self) -> None:
        """End the status line."""
        if self.enabled and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0
