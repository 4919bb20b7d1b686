"""One robot's controller between messages: its neighbour table, its state, the law.

The async runtime and the event simulator drive the same object: `hear` each broadcast
that reaches the robot, `sample` at each of its sampling times. Which variant of the
robot it is decides how it remembers its neighbours and what gain its law uses.

A controller runs the reference law (`agents.law.step`) unless it is `compiled`: then
each step is `agents.fastlaw.law_step`, the law's compiled mirror, bit for bit the same
command and state (tests/test_fastsim.py, tests/test_controller.py) at a tenth of the
CPU; numba is imported only by a controller that asks for it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal, Protocol

from zenform.agents.law import Agreement, Fold, LawParams, StepResult, step
from zenform.agents.neighbours import PAPER_MEMORY, Heard, Memory, NeighbourTable
from zenform.agents.ranges import Count, Fraction, NonNegativeFloat, NonNegativeInt
from zenform.agents.state import AgentState, Broadcast, NeighbourMsg, Relay


class StepFn(Protocol):
    """One step of the law: `agents.law.step`, or its compiled mirror `CompiledStep`."""

    def __call__(
        self, state: AgentState, x: float, y: float, neighbours: Sequence[NeighbourMsg],
        law: LawParams, held: Sequence[NeighbourMsg] = (), quiet: Sequence[int] = (), /,
    ) -> StepResult:  # fmt: skip
        """(state, sensed pose, neighbours, params, held, quiet) -> command and new state."""
        ...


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
        agreement: how a row agrees (robust): "average" (the paper's averages),
            "chain" (phi by min-consensus, each robot s1 from its upstream neighbour) or
            "push" (phi by min-consensus, a line robot to s1 past its left neighbour or
            s1 before its right one, whichever is farther).
        relay_ahead: relay the side robots' offsets from where the relayer's own step
            takes it, less the drift (robust): a relay chain through robots moving along
            their rows was off by their steps, up to tenths of a metre deep in the rows.
        fold: how stage two folds the line (robust): "paper" (the conveyor) or "direct"
            (each robot straight to its slot of (2) from z_1's relayed position).
        hold: periods past the ttl a silent neighbour is still held by keep_connected,
            at the position its last message gave (robust; 0: never): a robot that dies
            stands still, and without it the others flew to their sites and left it
            out of range (docs/algorithm.md, "Holding a silent neighbour").
        rejoin: with the direct fold, a robot without an ID that hears robots of stage
            two takes a vacant site's ID (robust; docs/algorithm.md, "Rejoining stage
            two"): a restarted robot starts afresh in stage one.
        start_hold: samples a robot commands zero velocity when it starts (robust,
            asynchronous runs; 0: none), its law running all the same: its neighbours
            hear it, and it them, before it moves. keep_connected holds a link only at an
            end that has heard the other (docs/algorithm.md, "The first messages, lost").
    """

    name: VariantName = "robust"  # as the config's agent.variant
    # the ranges are checked where a variant is read (msgspec: the setup reply, the config)
    ttl: Count = 20
    extrapolate: bool = True
    dedup: bool = True
    gain: Fraction = 1.0
    keep_count: bool = True
    pose_weight: Fraction = 0.3
    keep_connected: bool = True
    link_margin: NonNegativeFloat = 1.0
    agreement: Agreement = "push"
    relay_ahead: bool = True
    fold: Fold = "direct"
    hold: NonNegativeInt = 150
    rejoin: bool = True
    start_hold: NonNegativeInt = 10

    @property
    def memory(self) -> Memory:
        """How this variant keeps its neighbours' messages."""
        if self.name == "paper":
            return PAPER_MEMORY
        return Memory(
            ttl=float(self.ttl),
            extrapolate=self.extrapolate,
            dedup=self.dedup,
            hold=float(self.hold if self.keep_connected else 0),
        )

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
                rejoin=False,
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
            rejoin=self.rejoin,
        )


PAPER = Variant("paper")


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


def _row(b: Broadcast) -> list[float]:
    """`b` as a row of `agents.fastlaw` (its `pack`, into a list: one array for all rows)."""
    w1, w2 = b.w1, b.w2
    return [
        b.K, b.psi, b.phi, b.xi, b.N, b.stage, b.calm, b.anchor, b.descending, b.arrival,
        -1.0 if w1 is None else w1.hops, 0.0 if w1 is None else w1.dq,
        0.0 if w1 is None else w1.dc, -1.0 if w2 is None else w2.hops,
        0.0 if w2 is None else w2.dq, 0.0 if w2 is None else w2.dc,
    ]  # fmt: skip


def _broadcast(v: list[float]) -> Broadcast:
    """The Broadcast a row (as a list) holds: `agents.fastlaw.unpack`."""
    return Broadcast(
        int(v[0]), v[1], v[2], int(v[3]), int(v[4]), int(v[5]), bool(v[6]), bool(v[7]),
        bool(v[8]), int(v[9]),
        None if v[10] < 0 else Relay(v[11], v[12], int(v[10])),
        None if v[13] < 0 else Relay(v[14], v[15], int(v[13])),
    )  # fmt: skip


class CompiledStep:
    """`agents.law.step` run by its compiled mirror `agents.fastlaw.law_step`, bit for bit.

    Args:
        law: the law's parameters (every call must pass these).
    """

    def __init__(self, law: LawParams) -> None:
        import numpy as np

        from zenform.agents import fastlaw  # numba: only a robot that runs compiled pays for it

        self._np = np
        self._law_step = fastlaw.law_step
        self._law_step_held = fastlaw.law_step_held
        self._law = law
        self._params = fastlaw.params_vector(law)
        self._width = fastlaw.NS
        self._out = np.zeros(fastlaw.NS)
        self._none = (  # no neighbours: the kernel still wants arrays of one row
            np.zeros(1, dtype=np.int64),
            np.zeros(1),
            np.zeros(1),
            np.zeros((1, fastlaw.NS)),
        )
        # numba loads the kernel from its cache at the first call (~0.3 s): here, not at
        # the robot's first sample
        alone = np.array(_row(Broadcast(K=1, psi=0.0, phi=0.0)))
        self._law_step(0, alone, 0, 0.0, 0.0, *self._none, 0, self._params, self._out)

    def __call__(
        self, state: AgentState, x: float, y: float, neighbours: Sequence[NeighbourMsg],
        law: LawParams, held: Sequence[NeighbourMsg] = (), quiet: Sequence[int] = (),
    ) -> StepResult:  # fmt: skip
        """One step of the law: the same arguments and result as `agents.law.step`."""
        if law is not self._law and law != self._law:
            raise ValueError("CompiledStep: called with other parameters than it was made for")
        np = self._np
        # the law's sums run in id order (agents.law.step sorts them the same way)
        nbs = sorted(neighbours, key=_neighbour_id)
        m = len(nbs)
        if m:
            ids = np.array([n.id for n in nbs], dtype=np.int64)
            xs = np.array([n.x for n in nbs])
            ys = np.array([n.y for n in nbs])
            rows = np.array([_row(n.shared) for n in nbs])
        else:
            ids, xs, ys, rows = self._none
        me = np.array(_row(state.shared))
        out = self._out
        if held:
            held = sorted(held, key=_neighbour_id)
            quiet_ids = set(quiet)
            vx, vy, calm = self._law_step_held(
                state.id, me, state.calm_steps, x, y, ids, xs, ys, rows, m,
                np.array([h.id for h in held], dtype=np.int64), np.array([h.x for h in held]),
                np.array([h.y for h in held]),
                np.array([1.0 if h.id in quiet_ids else 0.0 for h in held]), len(held),
                self._params, out,
            )  # fmt: skip
        else:
            vx, vy, calm = self._law_step(
                state.id, me, state.calm_steps, x, y, ids, xs, ys, rows, m, self._params, out
            )
        shared = _broadcast(out.tolist())
        return StepResult(vx, vy, AgentState(state.id, shared, int(calm)))


def _neighbour_id(m: NeighbourMsg) -> int:
    return m.id


class Controller:
    """The robot's side of an asynchronous run, free of clocks and I/O.

    Args:
        state: its initial state (its id included).
        law: the law's parameters.
        variant: which robot it is.
        compiled: run the law compiled (`CompiledStep`, bit for bit the reference).
    """

    def __init__(
        self, state: AgentState, law: LawParams, variant: Variant = PAPER, compiled: bool = False
    ) -> None:
        self.state = state
        self.variant = variant
        self.law = variant.law(law)
        self.law_step: StepFn = CompiledStep(self.law) if compiled else step  # the law
        reach = self.law.r - 2 * self.law.link_margin  # keep_connected's longest kept link
        self.table = NeighbourTable(law.T, variant.memory, self.law.v0, self.law.gain, reach)
        self.position: tuple[float, float] | None = None  # where it took itself to be
        self._still = variant.start_hold if variant.name == "robust" else 0  # samples left
        self._last: tuple[float, float, float, float, float] | None = None  # t, x, y, vx, vy

    @property
    def shared(self) -> Broadcast:
        """What it broadcasts now."""
        return self.state.shared

    def hear(self, msg: Heard) -> None:
        """Keep a neighbour's broadcast that reached the robot."""
        self.table.put(msg)

    def lockstep(self, x: float, y: float) -> StepResult:
        """One step of the paper's synchronous system on this round's broadcasts, from (x, y)."""
        result = self.law_step(self.state, x, y, self.table.take(), self.law)
        self.state = result.state
        return result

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
        neighbours = self.table.at(t, x, y)
        held = self.table.held(t) if self.table.memory.hold > 0.0 else []
        quiet = self.table.quiet(t) if held else []
        result = self.law_step(self.state, x, y, neighbours, self.law, held, quiet)
        if self._still > 0:  # start_hold: the law runs, the robot stands
            self._still -= 1
            result = StepResult(0.0, 0.0, result.state)
        self.state = result.state
        self.position = (x, y)
        self._last = (t, x, y, result.vx, result.vy)
        return result
