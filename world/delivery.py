"""Delivery decisions: which broadcast reaches which robot, and when.

The broker asks a `Channel` once per (sender, receiver, sequence number) for every pair
within range. This is the one piece the fault models replace; the fault-free channel
delivers everything at once.
"""

from __future__ import annotations

from typing import Protocol


class Channel(Protocol):
    """Decides the fate of one message on one directed link."""

    def delay(self, sender: int, receiver: int, seq: int) -> float | None:
        """Simulated seconds until the message arrives, or None if it never does."""
        ...


class PerfectChannel:
    """Every message arrives, at once."""

    def delay(self, sender: int, receiver: int, seq: int) -> float | None:
        """Zero: delivered immediately."""
        return 0.0
