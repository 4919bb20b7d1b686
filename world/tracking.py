"""What a run accumulates while it goes: the log, the metric, the moments that matter.

Used alike by the in-process simulator and by the world broker, so that `sim` and
`launch` runs are measured and logged the same way.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from zenform.agents.lawapi import Law, Measure
from zenform.agents.state import STAGE_RECTANGLE, Broadcast
from zenform.world.formation import LatticeFit, fit_lattice, is_formed
from zenform.world.phases import PhaseClock, StageOneView
from zenform.world.runlog import (
    LogWriter,
    agents_record,
    deliveries_record,
    law_agents_record,
    pose_record,
)
from zenform.world.spatial import Links

# A run that stays formed this long counts as finished even if its error never falls to
# the final tolerance: under faults the robots jitter about their sites for ever.
FORMED_HOLD = 10.0  # s of simulated time


def consensus_K(shared: list[Broadcast]) -> int | None:
    """K̄ if every robot holds the same K, else None."""
    return agreed_K([s.K for s in shared])


def stage_one_view(shared: Sequence[Broadcast]) -> StageOneView:
    """The stage-one variables of every robot, from their broadcasts."""
    return StageOneView(
        K=np.array([s.K for s in shared]),
        psi=np.array([s.psi for s in shared]),
        phi=np.array([s.phi for s in shared]),
        calm=np.array([s.calm for s in shared]),
        N=np.array([s.N for s in shared]),
    )


def agreed_K(Ks: Sequence[int]) -> int | None:
    """K̄ if every robot holds the same K (Ks: each robot's K), else None."""
    first = Ks[0]
    return first if all(k == first for k in Ks) else None


class Scored(Protocol):
    """A metric's result: at least its error, m."""

    @property
    def error(self) -> float:
        """How far the swarm is from the formation, m."""
        ...


@dataclass
class Tracker:
    """What every run accumulates, whatever its law: counts, connectivity, the metric's verdict.

    Attributes:
        log: the run log, or None; its `LogPolicy` decides which records are kept.
        stride: keep every stride-th pose sample for the trajectory plot.
    """

    log: LogWriter | None
    stride: int
    trajectory: list[np.ndarray] = field(default_factory=list)
    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    disconnected_at: float | None = None
    time_to_form: float | None = None
    formed: bool = False
    error: float = float("inf")  # the metric's last error, m
    measured_at: int = -1  # sample index of the last measurement
    formed_since: float | None = None  # start of the current formed stretch, s
    centroids: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, centroid)

    def observe(
        self, k: int, t: float, positions: np.ndarray, shared: list[Any],
        links: Links | None = None,
    ) -> None:  # fmt: skip
        """Record sample k: ground truth and every robot's broadcast (and a sync round)."""
        raise NotImplementedError

    def measure(self, k: int, t: float, positions: np.ndarray, shared: list[Any]) -> Scored:
        """Evaluate the law's metric now, and log it."""
        raise NotImplementedError

    def finished(self, t: float, final_tolerance: float, shared: list[Any]) -> bool:
        """What `run.stop_when_formed` stops on (see `settled`)."""
        raise NotImplementedError

    def record(
        self, k: int, t: float, positions: np.ndarray, agents: Callable[[], dict[str, Any]]
    ) -> None:
        """Sample k's ground truth for the trajectory, and (if kept) its log records."""
        if k % self.stride == 0:
            self.trajectory.append(positions.copy())
        if self.log is not None and self.log.policy.keeps_state(k):  # built only if kept
            self.log.write(pose_record(k, t, positions))
            self.log.write(agents())

    def round(self, k: int, t: float, links: Links) -> None:
        """Record one synchronous broadcast round: every link delivered."""
        self.sent += links.n
        self.delivered += links.links
        if self.disconnected_at is None and not links.connected():
            self.disconnected_at = t
        if self.log is not None and self.log.policy.keeps_decisions(k):
            self.log.write(
                deliveries_record(k, t, links.senders, links.receivers, [0] * links.links)
            )

    def verdict(
        self, k: int, t: float, positions: np.ndarray, error: float, formed: bool,
        extra: dict[str, Any] | None = None,
    ) -> None:  # fmt: skip
        """Take the metric's verdict at sample k (time t, s), and log it."""
        self.error = error
        self.measured_at = k
        self.centroids = [*self.centroids[-1:], (t, positions.mean(axis=0))]
        self.formed = formed
        if formed and self.time_to_form is None:
            self.time_to_form = t
        if not formed:
            self.formed_since = None
        elif self.formed_since is None:
            self.formed_since = t
        if self.log is not None:
            self.log.write(
                {"kind": "metric", "t": t, "error": error, **(extra or {}), "formed": formed}
            )

    def settled(self, t: float, final_tolerance: float, done: bool) -> bool:
        """What `run.stop_when_formed` stops on, told whether every robot says it is done.

        Formed, done, and either within `final_tolerance` (m) or formed for
        `FORMED_HOLD` s.
        """
        if not self.formed or self.formed_since is None or not done:
            return False
        return self.error <= final_tolerance or t - self.formed_since >= FORMED_HOLD

    def velocity(self) -> list[float]:
        """The swarm centroid's velocity over the last metric period, m/s."""
        if len(self.centroids) != 2:
            return [0.0, 0.0]
        (t0, c0), (t1, c1) = self.centroids
        return ((c1 - c0) / (t1 - t0)).tolist() if t1 > t0 else [0.0, 0.0]


@dataclass
class RunTracker(Tracker):
    """A run of the rectangle law: Definition 2.1's fit, and its stages' moments.

    Attributes:
        s1: spacing within a row, m.
        s2: spacing between rows, m.
        shift: every other row's shift along the rows, in s1 (0: (2); docs/patterns.md).
    """

    s1: float = field(kw_only=True)
    s2: float = field(kw_only=True)
    shift: float = field(default=0.0, kw_only=True)  # of every other row, in s1 (patterns)
    stage_two_at: float | None = None
    fit: LatticeFit | None = None
    phases: PhaseClock = field(default_factory=PhaseClock)  # the stage-one milestones

    def observe(
        self,
        k: int,
        t: float,
        positions: np.ndarray,
        shared: list[Broadcast],
        links: Links | None = None,
    ) -> None:
        """Record sample k: ground truth and every robot's variables (and a sync round)."""
        self.observe_swarm(
            k,
            t,
            positions,
            any(s.stage == STAGE_RECTANGLE for s in shared),
            lambda: agents_record(k, t, shared),
            links,
            lambda: stage_one_view(shared),
        )

    def observe_swarm(
        self,
        k: int,
        t: float,
        positions: np.ndarray,
        stage_two: bool,
        agents: Callable[[], dict[str, Any]],
        links: Links | None = None,
        view: Callable[[], StageOneView] | None = None,
    ) -> None:
        """`observe` for any engine: whether a robot is in stage two, the `agents` record.

        `view` gives the robots' stage-one variables; it is called only in stage one,
        while a milestone of `world.phases` is still to come.
        """
        if self.stage_two_at is None and stage_two:
            self.stage_two_at = t
        if view is not None and self.stage_two_at is None and self.phases.pending():
            self.phases.observe(t, view())
        self.record(k, t, positions, agents)
        if links is not None:
            self.round(k, t, links)

    def measure(
        self, k: int, t: float, positions: np.ndarray, shared: list[Broadcast]
    ) -> LatticeFit:
        """Evaluate Definition 2.1 now, and log it."""
        return self.measure_K(k, t, positions, [s.K for s in shared])

    def measure_K(self, k: int, t: float, positions: np.ndarray, Ks: Sequence[int]) -> LatticeFit:
        """`measure` for any engine, from each robot's K."""
        agreed = agreed_K(Ks)
        K = agreed if agreed is not None else collections.Counter(Ks).most_common(1)[0][0]
        fit = fit_lattice(positions, self.s1, self.s2, min(K, len(Ks)), shift=self.shift)
        self.fit = fit
        self.verdict(k, t, positions, fit.error, is_formed(fit, self.s1, self.s2, agreed),
                     {"K": agreed})  # fmt: skip
        return fit

    def finished(self, t: float, final_tolerance: float, shared: list[Broadcast]) -> bool:
        """What `run.stop_when_formed` stops on.

        Formed, every robot in stage two, and either within `final_tolerance` (m) or
        formed for `FORMED_HOLD` s.
        """
        return self.finished_stages(
            t, final_tolerance, all(b.stage == STAGE_RECTANGLE for b in shared)
        )

    def finished_stages(self, t: float, final_tolerance: float, all_stage_two: bool) -> bool:
        """`finished` for any engine, told whether every robot is in stage two."""
        return self.fit is not None and self.settled(t, final_tolerance, all_stage_two)


@dataclass
class LawTracker(Tracker):
    """A run of any law (`agents.lawapi.Law`): its own metric, every broadcast logged.

    Attributes:
        law: the law.
        params: its parameters.
    """

    law: Law = field(kw_only=True)
    params: Any = field(kw_only=True)

    def observe(
        self, k: int, t: float, positions: np.ndarray, shared: list[Any],
        links: Links | None = None,
    ) -> None:  # fmt: skip
        """Record sample k: ground truth and every robot's broadcast (and a sync round)."""
        self.record(k, t, positions, lambda: law_agents_record(k, t, self.law, shared))
        if links is not None:
            self.round(k, t, links)

    def measure(self, k: int, t: float, positions: np.ndarray, shared: list[Any]) -> Measure:
        """Evaluate the law's metric now, and log it."""
        measure = self.law.measure(positions, shared, self.params)
        self.verdict(k, t, positions, float(measure.error), bool(measure.formed))
        return measure

    def finished(self, t: float, final_tolerance: float, shared: list[Any]) -> bool:
        """Formed, and within `final_tolerance` (m) or formed for `FORMED_HOLD` s."""
        return self.settled(t, final_tolerance, True)
