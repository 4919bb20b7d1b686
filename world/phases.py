"""Where a run's time goes: the milestones of stage one, seen from the robots' variables.

A run passes four milestones before it forms (docs/scaling.md defines each and why):

- **agreed**: every robot holds the same K, and the spread (max − min) of ψ and of φ
  over the swarm is at most `AGREEMENT_TOL` rad: the consensus of (4)–(8);
- **aligned**: after agreed, every robot is calm (`Broadcast.calm`): on its line L_i
  and at its target Q_i along it, both within the law's settle tolerance (before the
  agreement a robot that has heard no neighbour yet is calm too: that is no line);
- **counted**: some robot holds an ID (N ≥ 1): the line was detected somewhere;
- **stage two**: some robot is in stage two (the count reached n).

Each is the first sampled time its condition held, checked only in stage one (before
any robot is in stage two: afterwards the stage-one variables are the rows' business).
`phase_durations` turns the milestones and the time to form into the time spent in
each phase, so that the phases of a formed run add up to its time to form.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np

AGREEMENT_TOL: Final = 1e-4  # rad: the spread of ψ and φ counted as agreement
# (the default `agent.phi_tol`, which the line detector allows between neighbours)

MILESTONES: Final = ("agreed_at", "aligned_at", "counted_at", "stage_two_at")
PHASES: Final = ("consensus", "line", "detection", "count", "stage_two")
"""Phase i ends at milestone i (the last, stage_two, at the time to form)."""


@dataclass(frozen=True)
class StageOneView:
    """The variables of every robot that the stage-one milestones read.

    Attributes:
        K: (n,) each robot's K.
        psi: (n,) each robot's ψ, rad.
        phi: (n,) each robot's φ, rad.
        calm: (n,) whether each robot said it was calm.
        N: (n,) each robot's ID (0: not counted).
    """

    K: np.ndarray
    psi: np.ndarray
    phi: np.ndarray
    calm: np.ndarray
    N: np.ndarray


def agreed(view: StageOneView) -> bool:
    """Whether every robot holds the same K and ψ, φ within `AGREEMENT_TOL`."""
    return bool(
        view.K.min() == view.K.max()
        and np.ptp(view.psi) <= AGREEMENT_TOL
        and np.ptp(view.phi) <= AGREEMENT_TOL
    )


def aligned(view: StageOneView) -> bool:
    """Whether every robot is calm."""
    return bool(np.all(view.calm))


def counted(view: StageOneView) -> bool:
    """Whether some robot holds an ID."""
    return bool(np.any(view.N > 0))


@dataclass
class PhaseClock:
    """The first times the stage-one milestones held (None: not yet, or never)."""

    agreed_at: float | None = None
    aligned_at: float | None = None
    counted_at: float | None = None

    def pending(self) -> bool:
        """Whether some stage-one milestone has not been seen yet."""
        return self.agreed_at is None or self.aligned_at is None or self.counted_at is None

    def observe(self, t: float, view: StageOneView) -> None:
        """Check the milestones not yet seen at sample time t (s)."""
        if self.agreed_at is None and agreed(view):
            self.agreed_at = t
        if self.aligned_at is None and self.agreed_at is not None and aligned(view):
            self.aligned_at = t
        if self.counted_at is None and counted(view):
            self.counted_at = t


def phase_durations(
    milestones: Mapping[str, float | None], time_to_form: float | None
) -> dict[str, float | None]:
    """The time spent in each phase of `PHASES`, s.

    Phase i runs from the end of phase i − 1 (0 for the first) to the end of phase i,
    which is milestone i, or the time to form for stage two. A milestone never seen (a
    calm that never held everywhere at once, say) takes the time of the next one seen,
    and a milestone seen before an earlier one ends no sooner than it: the ends are the
    running maximum. So the phases never overlap, and those of a formed run add up to
    its time to form. A phase whose end was never reached is None. An aligned_at before
    agreed_at is no line (`PhaseClock` never records one) and is taken as not seen.

    Args:
        milestones: the times of `MILESTONES` (None: not reached).
        time_to_form: the run's time to form, or None.

    Returns:
        {phase: seconds or None}, in the order of `PHASES`.
    """
    ends: list[float | None] = [milestones.get(m) for m in MILESTONES] + [time_to_form]
    if ends[1] is not None and (ends[0] is None or ends[1] < ends[0]):
        ends[1] = None
    for i in range(len(ends) - 2, -1, -1):  # never seen: the next one seen
        if ends[i] is None:
            ends[i] = ends[i + 1]
    durations: dict[str, float | None] = {}
    previous = 0.0
    for phase, end in zip(PHASES, ends, strict=True):
        if end is None:
            durations[phase] = None
            continue
        end = max(end, previous)
        durations[phase] = end - previous
        previous = end
    return durations
