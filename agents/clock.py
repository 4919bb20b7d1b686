"""A robot's sampling clock: its phase, its own period T(1 + e_i) and per-step jitter.

Clocks here are the robots' control loops, not their time-keeping: every robot reads
the same (synchronised, NTP-like) time to stamp its messages, but samples on its own
schedule. Sample k of robot i is at

    t_i(k) = phase_i + k T (1 + e_i) + j_i(k) T,

with e_i drawn once within +-`clocks.skew` and j_i(k) drawn per step within
+-`clocks.jitter` (< 1/2, so samples stay in order), and never before 0. The world
knows every clock (it sends each robot its own at setup) and so ticks each robot a
little before each of its samples, in the simulator and in a launched run alike.
"""

from __future__ import annotations

from dataclasses import dataclass

from zenform.agents.draws import uniform

JITTER_DRAW = 0  # purpose counter of the per-step jitter draws


@dataclass(frozen=True, slots=True)
class SampleClock:
    """When one robot samples.

    Attributes:
        robot: the robot's id (names its jitter draws).
        T: nominal period, s.
        phase: time of sample 0 before jitter, s, in [0, T).
        rate: e_i: its period is T (1 + rate).
        jitter: largest per-step offset, as a fraction of T, in [0, 0.5).
        key: the run's key of clock draws.
    """

    robot: int
    T: float
    phase: float = 0.0
    rate: float = 0.0
    jitter: float = 0.0
    key: int = 0

    def time(self, k: int) -> float:
        """Simulated time of sample k, s."""
        t = self.phase + k * self.T * (1.0 + self.rate)
        if self.jitter:
            u = float(uniform(self.key, self.robot, k, JITTER_DRAW))
            t += self.jitter * self.T * (2.0 * u - 1.0)
        return max(0.0, t)

    def first_after(self, t: float) -> int:
        """The index of the first sample at or after time t (a robot joining late)."""
        period = self.T * (1.0 + self.rate)
        k = max(0, int((t - self.phase) / period) - 1)
        while self.time(k) < t:
            k += 1
        return k
