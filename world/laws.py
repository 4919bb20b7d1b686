"""A law as the asynchronous world runs it: its robots, and how a run of them is measured.

The event simulator knows no law: it asks `Robots` for robot i at its start (or
restart) and for the run's tracker. `RectangleRobots` gives the paper's law
(`agents.controller.Controller`, Definition 2.1's `RunTracker`); `LawRobots` any law of
the `agents.lawapi.Law` interface (`agents.lawrobot.LawRobot`, the law's own metric).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any, Protocol

from zenform.agents.controller import Controller, Variant
from zenform.agents.law import LawParams
from zenform.agents.lawapi import Law, Start
from zenform.agents.lawrobot import LawRobot, law_memory
from zenform.agents.lawwire import LawWire, Wire
from zenform.agents.neighbours import Heard, Memory
from zenform.agents.setup import LawStart, RectangleStart
from zenform.agents.state import STAGE_LINE, STAGE_RECTANGLE, AgentState, Broadcast
from zenform.agents.wire import RECTANGLE_WIRE, RectangleWire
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

    @property
    def wire(self) -> Wire:
        """How its broadcasts travel (a launched run)."""
        ...

    def initial_shared(self, i: int, initial: InitialConditions) -> Any:
        """Robot i's broadcast before it has said anything."""
        ...

    @property
    def variant(self) -> Variant:
        """Which robot runs the law."""
        ...

    def setup(self, i: int, initial: InitialConditions) -> RectangleStart | LawStart:
        """What the world tells robot i's process of the law at setup (a launched run)."""
        ...

    def snapshot(self, shared: list[Any]) -> dict[str, Any]:
        """What the law adds to the run's live snapshot (the progress line, the view)."""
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
        p = self.params
        return RunTracker(log, stride, s1=p.s1, s2=p.s2, shift=p.shift)

    @property
    def wire(self) -> RectangleWire:
        """`agents.wire.RECTANGLE_WIRE`."""
        return RECTANGLE_WIRE

    def initial_shared(self, i: int, initial: InitialConditions) -> Broadcast:
        """Its variables at k = 0."""
        ic = initial
        return AgentState.initial(i, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i])).shared

    def setup(self, i: int, initial: InitialConditions) -> RectangleStart:
        """The law's parameters, K_i(0), psi_i(0) and phi_i(0)."""
        ic = initial
        return RectangleStart(self.params, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i]))

    def snapshot(self, shared: list[Broadcast]) -> dict[str, Any]:
        """How many robots are in each stage, and every robot's K."""
        stages = collections.Counter(s.stage for s in shared)
        return {
            "stage1": stages.get(STAGE_LINE, 0),
            "stage2": stages.get(STAGE_RECTANGLE, 0),
            "K": [s.K for s in shared],
        }


@dataclass(frozen=True)
class LawRobots:
    """Any law of the `agents.lawapi.Law` interface, with its parameters.

    Attributes:
        law: the law.
        params: its parameters.
        period: the sampling period T, s.
        speed: the speed limit vmax, m/s.
        r: the communication radius, m.
        variant: which robot runs it (of its options: ttl, extrapolate, dedup).
        spec: its name, "package.module:Name" (told to a launched robot).
        values: its parameters as the config's `[law]` table gives them.
    """

    law: Law
    params: Any
    period: float
    speed: float
    r: float
    variant: Variant
    spec: str = ""
    values: tuple[tuple[str, Any], ...] = ()
    wire: LawWire = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "wire", LawWire(self.law))

    @property
    def memory(self) -> Memory:
        """How its robots keep their neighbours' messages."""
        v = self.variant
        return law_memory(v.name == "robust", v.ttl, v.extrapolate, v.dedup)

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

    def initial_shared(self, i: int, initial: InitialConditions) -> Any:
        """Its broadcast in the law's initial state."""
        return self.law.shared(self.law.initial(self.start(i, initial), self.params))

    def setup(self, i: int, initial: InitialConditions) -> LawStart:
        """The law's name and parameters, the world's, and the robot's start."""
        s = self.start(i, initial)
        return LawStart(self.spec, dict(self.values), s.n, self.period, self.speed, self.r,
                        s.x, s.y, s.heading)  # fmt: skip

    def snapshot(self, shared: list[Any]) -> dict[str, Any]:
        """Nothing of its own."""
        return {}
