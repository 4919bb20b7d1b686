"""A law as the asynchronous world runs it: its robots, and how a run of them is measured.

The event simulator knows no law: it asks `Robots` for robot i at its start (or
restart) and for the run's tracker. `RectangleRobots` gives the paper's law
(`agents.controller.Controller`, Definition 2.1's `RunTracker`); `LawRobots` any law of
the `agents.lawapi.Law` interface (`agents.lawrobot.LawRobot`, the law's own metric).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from zenform.agents.controller import Controller, Variant
from zenform.agents.law import LawParams
from zenform.agents.lawapi import Law, Start
from zenform.agents.lawrobot import LawRobot
from zenform.agents.neighbours import Heard, Memory
from zenform.agents.state import AgentState
from zenform.world.initial import InitialConditions
from zenform.world.runlog import LogWriter
from zenform.world.tracking import LawTracker, RunTracker, Tracker


class Commanded(Protocol):
    """What a robot's sample gives the world: the velocity it commands, m/s."""

    @property
    def vx(self) -> float:
        """m/s."""
        ...

    @property
    def vy(self) -> float:
        """m/s."""
        ...


class Robot(Protocol):
    """One robot between messages, as the world drives it."""

    position: tuple[float, float] | None  # where it took itself to be at its last sample

    @property
    def shared(self) -> Any:
        """What it broadcasts now."""
        ...

    def hear(self, msg: Heard) -> None:
        """Keep a neighbour's broadcast that reached it."""
        ...

    def sample(self, t: float, x: float, y: float) -> Commanded:
        """One step at time t (s) from the sensed position (x, y), m."""
        ...


class Robots(Protocol):
    """A law bound to its parameters: what the world needs of it."""

    @property
    def T(self) -> float:
        """The sampling period, s."""
        ...

    @property
    def vmax(self) -> float:
        """The speed limit of (1), m/s."""
        ...

    def robot(self, i: int, initial: InitialConditions) -> Robot:
        """Robot i as it starts (or restarts)."""
        ...

    def tracker(self, log: LogWriter | None, stride: int) -> Tracker:
        """The measurements of a run."""
        ...


@dataclass(frozen=True)
class RectangleRobots:
    """The paper's law: its parameters and which robot runs it.

    Attributes:
        params: the law's parameters.
        variant: which robot runs.
    """

    params: LawParams
    variant: Variant

    @property
    def T(self) -> float:
        """The sampling period, s."""
        return self.params.T

    @property
    def vmax(self) -> float:
        """The speed limit, m/s."""
        return self.params.vmax

    def robot(self, i: int, initial: InitialConditions) -> Controller:
        """Robot i with K_i(0), psi_i(0) and phi_i(0) of the initial conditions."""
        ic = initial
        state = AgentState.initial(i, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i]))
        return Controller(state, self.params, self.variant)

    def tracker(self, log: LogWriter | None, stride: int) -> RunTracker:
        """Definition 2.1's tracker."""
        return RunTracker(log, stride, s1=self.params.s1, s2=self.params.s2)


@dataclass(frozen=True)
class LawRobots:
    """Any law of the `agents.lawapi.Law` interface, with its parameters.

    Attributes:
        law: the law.
        params: its parameters.
        period: the sampling period T, s.
        speed: the speed limit vmax, m/s.
        memory: how its robots keep their neighbours' messages.
    """

    law: Law
    params: Any
    period: float
    speed: float
    memory: Memory

    @property
    def T(self) -> float:
        """The sampling period, s."""
        return self.period

    @property
    def vmax(self) -> float:
        """The speed limit, m/s."""
        return self.speed

    def start(self, i: int, initial: InitialConditions) -> Start:
        """What robot i knows at its start."""
        x, y = initial.positions[i].tolist()
        return Start(i, initial.n, x, y, float(initial.headings[i]))

    def robot(self, i: int, initial: InitialConditions) -> LawRobot:
        """Robot i in the law's initial state."""
        state = self.law.initial(self.start(i, initial), self.params)
        return LawRobot(self.law, self.params, state, self.period, self.memory)

    def tracker(self, log: LogWriter | None, stride: int) -> LawTracker:
        """The law's own metric."""
        return LawTracker(log, stride, law=self.law, params=self.params)
