"""One robot's controller between messages: its neighbour table, its state, the law.

The async runtime and the event simulator drive the same object: `hear` each broadcast
that reaches the robot, `sample` at each of its sampling times. Which variant of the
robot it is decides how it remembers its neighbours and what gain its law uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

from agents.law import Agreement, Fold, LawParams, StepResult, step
from agents.neighbours import PAPER_MEMORY, Heard, Memory, NeighbourTable
from agents.state import AgentState

VariantName = Literal["paper", "robust"]
VARIANTS: tuple[VariantName, ...] = ("paper", "robust")


@dataclass(frozen=True, slots=True)
class Variant:
    """Which robot runs: the paper's, or the robust one and its options.

    Attributes:
        name: "paper" (exactly the paper's law and memoryless robot) or "robust".
        ttl: periods a neighbour's message counts (robust). 20 (2 s at T = 0.1 s) rides
            out runs of lost messages: with 5, at 30% loss a line neighbour vanished
            every few seconds somewhere in the swarm, alpha/beta jumped by s1 and the
            line never settled.
        extrapolate: carry stale positions forward with the sender's velocity (robust).
        dedup: drop old and duplicate messages by sequence number (robust).
        gain: kappa on the corrections, in (0, 1] (robust; the paper's is 1). Below 1
            damps the deadbeat step's overshoot on late data, but forms ~25% slower.
        pose_weight: the weight of each sensed pose against where the robot's own
            commands took it (robust; 1 trusts every pose fully, as the paper does). A
            noisy pose moves its corrections by the noise, and the line detector's
            tolerance (2 mm at s1 = 1 m) is below a millimetre of noise; dead reckoning
            between fixes is exact under zero-order hold.
        keep_count: keep the ID N counted in stage one while the calm flickers (robust).
            Under loss, stage two spreads slowly; a line robot whose calm broke for a
            step lost its N, could not join stage two, counted again and took an ID
            another robot held.
        keep_connected: limit each step so that no link of the Gabriel graph of the
            neighbours stretches past r (robust; docs/algorithm.md, "Keeping the swarm
            connected").
        link_margin: with keep_connected, how far inside r/2 of a link's midpoint the
            robot stays, in periods of travel at vmax (vmax T each): room for stale
            neighbour positions (at most `link_room`).
        agreement: how a row agrees (robust): "average" (the paper's averages) or
            "chain" (phi by min-consensus, each robot s1 from its upstream neighbour).
        relay_ahead: relay the side robots' offsets from where the relayer's own step
            takes it, less the drift (robust): a relay chain through robots moving along
            their rows was off by their steps, up to tenths of a metre deep in the rows.
        fold: how stage two folds the line (robust): "paper" (the conveyor) or "direct"
            (each robot straight to its slot of (2) from z_1's relayed position).
    """

    name: VariantName = "paper"
    ttl: int = 20
    extrapolate: bool = True
    dedup: bool = True
    gain: float = 1.0
    keep_count: bool = True
    pose_weight: float = 0.3
    keep_connected: bool = True
    link_margin: float = 1.0
    agreement: Agreement = "average"
    relay_ahead: bool = True
    fold: Fold = "direct"

    @property
    def memory(self) -> Memory:
        """How this variant keeps its neighbours' messages."""
        if self.name == "paper":
            return PAPER_MEMORY
        return Memory(ttl=float(self.ttl), extrapolate=self.extrapolate, dedup=self.dedup)

    def law(self, law: LawParams) -> LawParams:
        """The law's parameters this variant runs with (the paper's gain is 1)."""
        if self.name != "robust":
            return replace(
                law,
                gain=1.0,
                keep_count=False,
                keep_connected=False,
                agreement="average",
                relay_ahead=False,
                fold="paper",
            )
        return replace(
            law,
            gain=self.gain,
            keep_count=self.keep_count,
            keep_connected=self.keep_connected,
            link_margin=min(self.link_margin * law.vmax * law.T, link_room(law)),
            agreement=self.agreement,
            relay_ahead=self.relay_ahead,
            fold=self.fold,
        )


PAPER = Variant()


def link_room(law: LawParams) -> float:
    """The largest link margin used, m: a quarter of what r leaves beyond the lattice's links.

    The lattice's links are its diagonals √(s1² + s2²) when those are within r (a
    square's diagonal is a Gabriel link: the other corners lie on its circle, not
    inside), else its sides. With room for the sides only, robots of neighbouring rows
    held each other for good where r is below about 1.8 s1 (docs/algorithm.md).
    """
    diagonal = math.hypot(law.s1, law.s2)
    longest = diagonal if diagonal < law.r else max(law.s1, law.s2)
    return max(0.0, law.r - longest) / 4


class Controller:
    """The robot's side of an asynchronous run, free of clocks and I/O.

    Args:
        state: its initial state (its id included).
        law: the law's parameters.
        variant: which robot it is.
    """

    def __init__(self, state: AgentState, law: LawParams, variant: Variant = PAPER) -> None:
        self.state = state
        self.variant = variant
        self.law = variant.law(law)
        self.table = NeighbourTable(law.T, variant.memory, self.law.v0, self.law.gain)
        self.position: tuple[float, float] | None = None  # where it took itself to be
        self._last: tuple[float, float, float, float, float] | None = None  # t, x, y, vx, vy

    def hear(self, msg: Heard) -> None:
        """Keep a neighbour's broadcast that reached the robot."""
        self.table.put(msg)

    def sample(self, t: float, x: float, y: float) -> StepResult:
        """One step of the law at time t (s) from the sensed position (x, y).

        `position` is then where the robot took itself to be: the sensed position, or
        (robust, `pose_weight` < 1) that blended with where its own commands took it.
        """
        weight = self.variant.pose_weight if self.variant.name == "robust" else 1.0
        if weight < 1.0 and self._last is not None:
            t0, x0, y0, vx, vy = self._last
            px, py = x0 + vx * (t - t0), y0 + vy * (t - t0)  # dead reckoning
            x, y = px + weight * (x - px), py + weight * (y - py)
        result = step(self.state, x, y, self.table.at(t), self.law)
        self.state = result.state
        self.position = (x, y)
        self._last = (t, x, y, result.vx, result.vy)
        return result
