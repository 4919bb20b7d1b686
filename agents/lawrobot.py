"""One robot of any law between messages: its neighbour table, its state, the law's step.

What `agents.controller.Controller` is to the rectangle law, for a law of the
`agents.lawapi.Law` interface: the event simulator (and the launcher's agents) `hear`
each broadcast that reaches the robot and `sample` it on its clock.
"""

from __future__ import annotations

from typing import Any

from zenform.agents.lawapi import Command, Law
from zenform.agents.neighbours import PAPER_MEMORY, Heard, Memory, NeighbourTable


def law_memory(robust: bool, ttl: int, extrapolate: bool, dedup: bool) -> Memory:
    """How a robot of another law keeps its neighbours: the paper's robot, or the robust one.

    The robust robot's options are the config's `agent.ttl`, `extrapolate` and `dedup`;
    positions are carried with the sender's commanded velocity (no law's prediction).
    """
    if not robust:
        return PAPER_MEMORY
    return Memory(ttl=float(ttl), extrapolate=extrapolate, dedup=dedup, predict=False)


class LawRobot:
    """A robot running `law` on what its table holds at each sample.

    Args:
        law: the law.
        params: its parameters.
        state: the robot's initial state.
        T: the sampling period, s.
        memory: how it keeps its neighbours' messages.
    """

    def __init__(self, law: Law, params: Any, state: Any, T: float, memory: Memory) -> None:
        self.law = law
        self.params = params
        self.state = state
        self.table = NeighbourTable(T, memory)
        self.position: tuple[float, float] | None = None  # where it took itself to be

    @property
    def shared(self) -> Any:
        """What it broadcasts now."""
        return self.law.shared(self.state)

    def hear(self, msg: Heard) -> None:
        """Keep a neighbour's broadcast that reached the robot."""
        self.table.put(msg)

    def lockstep(self, x: float, y: float) -> Command[Any]:
        """One step of the synchronous system on this round's broadcasts, from (x, y)."""
        command = self.law.step(self.state, x, y, self.table.take(), self.params)
        self.state = command.state
        return command

    def sample(self, t: float, x: float, y: float) -> Command[Any]:
        """One step of the law at time t (s) from the sensed position (x, y)."""
        neighbours = self.table.at(t, x, y)
        command = self.law.step(self.state, x, y, neighbours, self.params)
        self.state = command.state
        self.position = (x, y)
        return command
