"""The in-process synchronous simulator: the paper's discrete-time system, exactly.

Every step k: each robot broadcasts its variables with its position p_i(kT); the world
delivers each broadcast to the robots within r; every robot runs one step of the law on
what it received; the world integrates (1). Deterministic: no clock, no threads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from zenform.agents.law import LawParams, step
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
    states: list[AgentState]
    links: Neighbourhoods


@dataclass
class Simulator:
    """Steps all robots synchronously with the paper's timing.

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
        self.positions = ic.positions.copy()
        self.states = [
            AgentState.initial(i, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i]))
            for i in range(ic.n)
        ]

    @property
    def t(self) -> float:
        """Simulated time of the current step, s."""
        return self.k * self.params.T

    def Ks(self) -> list[int]:
        """Every robot's K."""
        return [s.shared.K for s in self.states]

    def stages(self) -> list[int]:
        """Every robot's stage."""
        return [s.shared.stage for s in self.states]

    def shared(self) -> list[Broadcast]:
        """Every robot's variables."""
        return [s.shared for s in self.states]

    def advance(self, observe: Callable[[SwarmSnapshot], None] | None = None) -> Neighbourhoods:
        """Run step k -> k + 1; `observe` sees the swarm at step k before it moves."""
        links = neighbourhoods(self.positions, self.r)
        msgs = [
            NeighbourMsg(i, float(x), float(y), s.shared)
            for i, ((x, y), s) in enumerate(zip(self.positions, self.states, strict=True))
        ]
        if observe is not None:
            observe(SwarmSnapshot(self.k, self.t, self.positions, self.states, links))
        velocities = np.empty_like(self.positions)
        states = []
        senders, start = links.senders.tolist(), links.start.tolist()  # plain ints: faster
        for i, (own, m) in enumerate(zip(self.states, msgs, strict=True)):
            heard = [msgs[j] for j in senders[start[i] : start[i + 1]]]
            result = step(own, m.x, m.y, heard, self.params)
            velocities[i] = result.vx, result.vy
            states.append(result.state)
        self.positions = integrate(self.positions, velocities, self.params.T, self.params.vmax)
        self.states = states
        self.k += 1
        return links
