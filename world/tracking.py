"""What a run accumulates while it goes: the log, the metric, the moments that matter.

Used alike by the in-process simulator and by the world broker, so that `sim` and
`launch` runs are measured and logged the same way.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from zenform.agents.state import STAGE_RECTANGLE, Broadcast
from zenform.world.formation import LatticeFit, fit_lattice, is_formed
from zenform.world.phases import PhaseClock, StageOneView
from zenform.world.runlog import LogWriter, agents_record, deliveries_record, pose_record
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


@dataclass
class RunTracker:
    """Accumulates the measurements of one run and writes its log records.

    Attributes:
        s1: spacing within a row, m.
        s2: spacing between rows, m.
        log: the run log, or None; its `LogPolicy` decides which records are kept.
        stride: keep every stride-th pose sample for the trajectory plot.
    """

    s1: float
    s2: float
    log: LogWriter | None
    stride: int
    trajectory: list[np.ndarray] = field(default_factory=list)
    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    disconnected_at: float | None = None
    stage_two_at: float | None = None
    time_to_form: float | None = None
    fit: LatticeFit | None = None
    formed: bool = False
    measured_at: int = -1  # sample index of the last measurement
    formed_since: float | None = None  # start of the current formed stretch, s
    centroids: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, centroid)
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
        if k % self.stride == 0:
            self.trajectory.append(positions.copy())
        if self.log is not None and self.log.policy.keeps_state(k):  # built only if kept
            self.log.write(pose_record(k, t, positions))
            self.log.write(agents())
        if links is not None:
            self.round(k, t, links)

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

    def measure(
        self, k: int, t: float, positions: np.ndarray, shared: list[Broadcast]
    ) -> LatticeFit:
        """Evaluate Definition 2.1 now, and log it."""
        return self.measure_K(k, t, positions, [s.K for s in shared])

    def measure_K(self, k: int, t: float, positions: np.ndarray, Ks: Sequence[int]) -> LatticeFit:
        """`measure` for any engine, from each robot's K."""
        agreed = agreed_K(Ks)
        K = agreed if agreed is not None else collections.Counter(Ks).most_common(1)[0][0]
        fit = fit_lattice(positions, self.s1, self.s2, min(K, len(Ks)))
        self.fit = fit
        self.measured_at = k
        self.centroids = [*self.centroids[-1:], (t, positions.mean(axis=0))]
        self.formed = is_formed(fit, self.s1, self.s2, agreed)
        if self.formed and self.time_to_form is None:
            self.time_to_form = t
        if not self.formed:
            self.formed_since = None
        elif self.formed_since is None:
            self.formed_since = t
        if self.log is not None:
            self.log.write(
                {"kind": "metric", "t": t, "error": fit.error, "K": agreed, "formed": self.formed}
            )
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
        if not self.formed or self.fit is None or self.formed_since is None:
            return False
        if not all_stage_two:
            return False
        return self.fit.error <= final_tolerance or t - self.formed_since >= FORMED_HOLD

    def velocity(self) -> list[float]:
        """The swarm centroid's velocity over the last metric period, m/s."""
        if len(self.centroids) != 2:
            return [0.0, 0.0]
        (t0, c0), (t1, c1) = self.centroids
        return ((c1 - c0) / (t1 - t0)).tolist() if t1 > t0 else [0.0, 0.0]
