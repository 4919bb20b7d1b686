"""The nemesis schedule as the world sees it: robots down for a while, or for good.

A kill stops a robot's process (SIGKILL); the world stops the robot where it is, and a
restart brings up a fresh process that asks the world for its setup again and joins at
its next sample. A pause freezes the process (SIGSTOP) while the world goes on applying
its last command, until SIGCONT. Partitions are the channel's (world.channel.Partition).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Outage:
    """One robot down from `start` to `end` (s; None: for good, a kill only).

    Attributes:
        robot: its id.
        kind: "kill" (its process dies; restarted at `end`) or "pause" (frozen until `end`).
        start: when, s of simulated time.
        end: when it comes back, or None.
    """

    robot: int
    kind: Literal["kill", "pause"]
    start: float
    end: float | None
