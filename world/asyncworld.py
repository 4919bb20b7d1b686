"""The asynchronous world, one core for two clocks: the broker's and the event simulator's.

What an asynchronous run's world is, whichever clock drives it: each robot moves with its
last command held (zero-order hold, clipped to vmax: kinematics (1) between samples);
who hears a broadcast is every robot within r of its sender when it is sent; a robot's
tick (its pose and what reached it) comes `TICK_LEAD` periods before its sample; each
link's fate is the channel's, counted and logged alike (`decide`); and a run ends as a
`RunResult`. `world.broker.Broker` (a launched run) and
`world.eventsim.EventSimulator` both use these, so the two worlds cannot drift apart; the
simulator's compiled twin `world.fastevents` takes `TICK_LEAD` and `RunResult` from here
and mirrors the rest in its kernels, tested event for event against the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from zenform.world.channel import Channel, Decisions, Fates
from zenform.world.spatial import Neighbourhoods, neighbourhoods
from zenform.world.tracking import Tracker

TICK_LEAD = 0.25  # x T: a robot's tick (pose + deliveries) comes this long before its sample
NEAR_SLACK = 1e-6  # relative slack on r + 2 vmax T, the reach of `InRange`'s candidates


TrackerT = TypeVar("TrackerT", bound=Tracker)


@dataclass
class RunResult(Generic[TrackerT]):
    """An asynchronous run as its world ends it.

    Attributes:
        steps: periods T elapsed (lockstep in the broker: steps done).
        t: simulated time at the end, s.
        positions: ground truth at the end, (n, 2).
        shared: every robot's last broadcast (the law's; `Broadcast`s of the rectangle's).
        tracker: the run's measurements.
        reason: why it ended (``duration``, ``formed``, ``interrupted``, ``error``, …).
        rejected: messages rejected by every process, by reason (launched runs).
        error: what went wrong, if reason is ``error``.
        wall_seconds: wall time of the run proper (launched: after every robot came up), s.
        refused: what the hub refused (`RefusalTap.counts`), or None if not counted.
    """

    steps: int
    t: float
    positions: np.ndarray
    shared: list[Any]
    tracker: TrackerT
    reason: str
    rejected: dict[str, int] = field(default_factory=dict)
    error: str | None = None
    wall_seconds: float = 0.0
    refused: dict[str, Any] | None = None


class ZeroOrderHold:
    """Every robot's true position while each moves with its last command, clipped to vmax.

    Each robot moves from where it was at its last change of command, with that command,
    ever since: a position is one multiply-add from its hold, whatever the steps between.

    Args:
        positions: where the robots start, (n, 2) m.
        vmax: the speed limit of (1), m/s.
    """

    def __init__(self, positions: np.ndarray, vmax: float) -> None:
        self.vmax = vmax
        self.positions = positions.astype(float).copy()
        self.velocities = np.zeros_like(self.positions)  # held, clipped
        self._from = self.positions.copy()
        self._since = np.zeros(len(self.positions))

    def position(self, i: int, t: float) -> tuple[float, float]:
        """Robot i's true position at time t (s)."""
        (x, y), (vx, vy) = self._from[i].tolist(), self.velocities[i].tolist()
        dt = t - float(self._since[i])
        return x + vx * dt, y + vy * dt

    def hold(self, i: int, t: float, vx: float, vy: float) -> None:
        """Robot i applies (vx, vy), clipped to vmax, from time t (s)."""
        self._from[i] = self.position(i, t)
        self._since[i] = t
        speed, vmax = math.hypot(vx, vy), self.vmax
        if speed > vmax:
            vx, vy = vx * vmax / speed, vy * vmax / speed
        self.velocities[i] = vx, vy

    def advance_to(self, t: float) -> None:
        """Every robot's true position at time t (s), in `positions`."""
        dt = t - self._since
        self.positions = self._from + self.velocities * dt[:, None]

    def place(self, positions: np.ndarray, t: float) -> None:
        """Every robot at `positions` at time t (s), standing (the lockstep world's step)."""
        self.positions = positions.astype(float).copy()
        self._from = self.positions.copy()
        self._since[:] = t
        self.velocities[:] = 0.0


class InRange:
    """Who is within r of a sender now: the receivers of its broadcast.

    The candidates are the pairs within r + 2 vmax T when they were found, at most a
    period before: no robot moves faster than vmax (its command is clipped when held), so
    every pair within r now is among them; the test itself is exact, at the time asked.

    Args:
        r: the communication radius, m.
        vmax: the speed limit, m/s.
        T: the period, s.
    """

    def __init__(self, r: float, vmax: float, T: float) -> None:
        self.r = r
        self.T = T
        self.reach = (r + 2.0 * vmax * T) * (1.0 + NEAR_SLACK)
        self._near: Neighbourhoods | None = None
        self._near_t = 0.0

    def links(
        self, positions: np.ndarray, senders: np.ndarray, t: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every robot within r of each sender at t: (which, receivers), by sender.

        Link l goes from senders[which[l]] to receivers[l]; which ascends, and each
        sender's receivers ascend (a sender is not its own receiver).
        """
        if self._near is None or t - self._near_t > self.T:
            self._near, self._near_t = neighbourhoods(positions, self.reach), t
        near = self._near
        first, counts = near.start[senders], near.start[senders + 1] - near.start[senders]
        of = np.repeat(np.arange(len(senders)), counts)  # each candidate's sender
        # candidate c of sender b is near.senders[first[b] + c - (where b's begin)]
        at = np.arange(len(of)) + (first - (np.cumsum(counts) - counts))[of]
        candidates = near.senders[at]
        d = positions[candidates] - positions[senders[of]]
        inside = np.hypot(d[:, 0], d[:, 1]) <= self.r
        return of[inside], candidates[inside]


def decide(
    channel: Channel,
    tracker: Tracker,
    decisions: Decisions | None,
    broadcasts: tuple[np.ndarray, np.ndarray, np.ndarray],
    which: np.ndarray,
    receivers: np.ndarray,
) -> Fates:
    """Each link's fate for broadcasts sent together, counted in `tracker` and logged.

    Args:
        channel: the delivery decisions.
        tracker: the run's message counts (sent, delivered, dropped).
        decisions: the period's decision log, or None (no log).
        broadcasts: (senders, seqs, sent times) of each broadcast.
        which: the broadcast of each link, ascending (`InRange.links`).
        receivers: the receiver of each link.
    """
    senders, seqs, sent = broadcasts
    fates = channel.send_many(senders, seqs, sent, which, receivers)
    tracker.sent += len(senders)
    tracker.delivered += int(np.count_nonzero(~fates.duplicate))
    tracker.dropped += len(fates.lost)
    if decisions is not None:
        decisions.add_many(senders, seqs, fates)
    return fates
