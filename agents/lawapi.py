"""What a control law is to zenform: the interface a law implements to run in it.

A law is a class with five members and two types (docs/writing-a-law.md builds one):

- `Params`: a frozen dataclass of its parameters, each with a default. The config's
  `[law]` table sets them by name; fields named like the world's own values (`n`, `T`,
  `vmax`, `r`: robots, period s, speed limit m/s, radius m) are filled from
  `swarm.n`, `params.T`, `params.vmax` and `params.r`.
- `schema`: its broadcast variables for the wire (`transport.schema.SharedSchema`), in
  the order `to_wire` gives them; the codec checks every message against it.
- `initial(start, params)`: a robot's state at its start (`Start`: its id, pose).
- `shared(state)`: what the robot broadcasts of its state.
- `step(state, x, y, neighbours, params)`: one pure step: the robot's sensed position
  and the neighbours it heard (`Neighbour`: id, position, their broadcast) → a `Command`
  (velocity, m/s, clipped to vmax by the world, and the new state). No I/O, clock,
  random draw or asyncio.
- `measure(positions, shared, params)`: the formation metric on the world's ground
  truth (`Measure`: the error in m, and whether that is formed).
- `to_wire(shared)` / `from_wire(values)`: the broadcast as the schema's tuple and back.

The paper's law (`rectangle`, and its `triangle` and `diamond`) keeps its own robot,
metric and compiled engines (`world.laws.RectangleRobots`); a law of this interface runs
on the reference engines of `zenform sim` (lockstep and async), on `zenform launch` (both
modes) and in sweeps, with the same channel, clocks and nemesis (`world.laws.LawRobots`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, Protocol, TypeVar

import numpy as np

from zenform.transport.schema import SharedSchema

S = TypeVar("S")  # a law's state


class LawError(Exception):
    """A law of the user's own cannot be had: not found, not a law, bad parameters."""

WORLD_FIELDS = ("n", "T", "vmax", "r")  # Params fields the world fills from its config


@dataclass(frozen=True, slots=True)
class Start:
    """What a robot knows when it starts.

    Attributes:
        id: its id, 0 … n - 1.
        n: how many robots the run has.
        x: its position, m.
        y: its position, m.
        heading: its initial heading, rad.
    """

    id: int
    n: int
    x: float
    y: float
    heading: float


@dataclass(frozen=True, slots=True)
class Command(Generic[S]):
    """One step's result: the velocity commanded (m/s) and the robot's new state."""

    vx: float
    vy: float
    state: S


@dataclass(frozen=True, slots=True)
class Measure:
    """The formation metric at one time.

    Attributes:
        error: how far the swarm is from the formation, m.
        formed: whether that counts as formed.
    """

    error: float
    formed: bool


class Neighbour(Protocol):
    """One neighbour as a robot heard it: its id, where it was, what it broadcast."""

    @property
    def id(self) -> int:
        """The sender's id (from the key its message came on, never its payload)."""
        ...

    @property
    def x(self) -> float:
        """Its position, m (carried to the sample)."""
        ...

    @property
    def y(self) -> float:
        """Its position, m."""
        ...

    @property
    def shared(self) -> Any:
        """Its broadcast, as the law's `from_wire` made it."""
        ...


class Law(Protocol):
    """A control law zenform can run (see the module's docstring)."""

    name: ClassVar[str]
    Params: ClassVar[type[Any]]
    schema: ClassVar[SharedSchema]

    def initial(self, start: Start, params: Any) -> Any:
        """A robot's state at its start."""
        ...

    def shared(self, state: Any) -> Any:
        """What a robot in `state` broadcasts."""
        ...

    def step(
        self, state: Any, x: float, y: float, neighbours: Sequence[Neighbour], params: Any
    ) -> Command[Any]:
        """One step: the sensed position and the neighbours heard → command and state."""
        ...

    def measure(self, positions: np.ndarray, shared: Sequence[Any], params: Any) -> Measure:
        """The formation metric of the ground truth `positions` (n, 2), m."""
        ...

    def to_wire(self, shared: Any) -> tuple[Any, ...]:
        """A broadcast as the schema's tuple of plain values."""
        ...

    def from_wire(self, values: tuple[Any, ...]) -> Any:
        """The schema's tuple as a broadcast."""
        ...
