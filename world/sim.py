"""The in-process synchronous simulator: the paper's discrete-time system, exactly.

Every step k: each robot broadcasts its variables with its position p_i(kT); the world
delivers each broadcast to the robots within r; every robot runs one step of the law on
what it received; the world integrates (1). Deterministic: no clock, no threads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from zenform.agents.law import LawParams, step
from zenform.agents.lawapi import Law, Start
from zenform.agents.state import AgentState, Broadcast, NeighbourMsg
from zenform.world.initial import InitialConditions
from zenform.world.kinematics import integrate
from zenform.world.spatial import Neighbourhoods, neighbourhoods


@dataclass
class SwarmSnapshot:
    """The swarm at one step: ground truth and every robot's state."""

    k: int
    t: float
    positions: np.ndarray
    states: list[Any]
    links: Neighbourhoods
    shared: list[Any]  # every robot's broadcast of this step


class Lockstep:
    """The paper's synchronous system for any law: every robot steps on step k's broadcasts.

    A subclass says what a robot's state is at k = 0, what it broadcasts and what one
    step of its law is; `advance` is the system itself.
    """

    r: float  # communication radius, m
    T: float  # the period, s
    vmax: float  # the speed limit of (1), m/s
    k: int
    positions: np.ndarray
    states: list[Any]

    def broadcast_of(self, state: Any) -> Any:
        """What a robot in `state` broadcasts."""
        raise NotImplementedError

    def step_of(self, state: Any, x: float, y: float, heard: list[NeighbourMsg]) -> Any:
        """One step of the law: a result with `vx`, `vy` (m/s) and the new `state`."""
        raise NotImplementedError

    @property
    def t(self) -> float:
        """Simulated time of the current step, s."""
        return self.k * self.T

    def shared(self) -> list[Any]:
        """Every robot's broadcast."""
        return [self.broadcast_of(s) for s in self.states]

    def advance(self, observe: Callable[[SwarmSnapshot], None] | None = None) -> Neighbourhoods:
        """Run step k -> k + 1; `observe` sees the swarm at step k before it moves."""
        links = neighbourhoods(self.positions, self.r)
        shared = self.shared()
        msgs = [
            NeighbourMsg(i, float(x), float(y), b)
            for i, ((x, y), b) in enumerate(zip(self.positions, shared, strict=True))
        ]
        if observe is not None:
            observe(SwarmSnapshot(self.k, self.t, self.positions, self.states, links, shared))
        velocities = np.empty_like(self.positions)
        states = []
        senders, start = links.senders.tolist(), links.start.tolist()  # plain ints: faster
        for i, (own, m) in enumerate(zip(self.states, msgs, strict=True)):
            heard = [msgs[j] for j in senders[start[i] : start[i + 1]]]
            result = self.step_of(own, m.x, m.y, heard)
            velocities[i] = result.vx, result.vy
            states.append(result.state)
        self.positions = integrate(self.positions, velocities, self.T, self.vmax)
        self.states = states
        self.k += 1
        return links


@dataclass
class Simulator(Lockstep):
    """Steps all robots of the paper's law synchronously with the paper's timing.

    Attributes:
        params: the law's parameters.
        r: communication radius, m.
        initial: the initial conditions.
    """

    params: LawParams
    r: float
    initial: InitialConditions
    k: int = 0
    positions: np.ndarray = field(init=False)
    states: list[AgentState] = field(init=False)

    def __post_init__(self) -> None:
        ic = self.initial
        self.T, self.vmax = self.params.T, self.params.vmax
        self.positions = ic.positions.copy()
        self.states = [
            AgentState.initial(i, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i]))
            for i in range(ic.n)
        ]

    def broadcast_of(self, state: AgentState) -> Broadcast:
        """Its coordination variables."""
        return state.shared

    def step_of(self, state: AgentState, x: float, y: float, heard: list[NeighbourMsg]) -> Any:
        """`agents.law.step`."""
        return step(state, x, y, heard, self.params)

    def Ks(self) -> list[int]:
        """Every robot's K."""
        return [s.shared.K for s in self.states]

    def stages(self) -> list[int]:
        """Every robot's stage."""
        return [s.shared.stage for s in self.states]


class LawSimulator(Lockstep):
    """Steps all robots of any law (`agents.lawapi.Law`) synchronously.

    Args:
        law: the law.
        params: its parameters.
        r: communication radius, m.
        T: the period, s.
        vmax: the speed limit, m/s.
        starts: each robot's start.
        positions: where they start, (n, 2) m.
    """

    def __init__(
        self, law: Law, params: Any, r: float, T: float, vmax: float,
        starts: list[Start], positions: np.ndarray,
    ) -> None:  # fmt: skip
        self.law, self.params = law, params
        self.r, self.T, self.vmax, self.k = r, T, vmax, 0
        self.positions = positions.astype(float).copy()
        self.states = [law.initial(start, params) for start in starts]

    def broadcast_of(self, state: Any) -> Any:
        """The law's `shared`."""
        return self.law.shared(state)

    def step_of(self, state: Any, x: float, y: float, heard: list[NeighbourMsg]) -> Any:
        """The law's `step`."""
        return self.law.step(state, x, y, heard, self.params)
