"""The world's setup reply to one robot: one type, written by the world, read by the robot.

The world (`world.broker`) builds a `Setup` and sends it as a plain map in the codec's
envelope (`encode_setup`); the robot's process (`agents.runtime`) reads it back with
`read_setup`, through the same type: msgspec checks every field against its declared
type and range, and a reply that does not fit is `Rejected`, naming the field.
"""

from __future__ import annotations

import math
import re
from dataclasses import fields
from typing import Annotated, Any, Final, Literal

import msgspec
from msgspec import Meta, Struct

from zenform.agents.controller import Variant
from zenform.agents.law import LawParams
from zenform.agents.lawapi import Start
from zenform.agents.ranges import BelowHalf, Count, NonNegativeFloat, NonNegativeInt, PositiveFloat
from zenform.transport import codec
from zenform.transport.codec import Rejected

__all__ = ["Clock", "Engine", "LawStart", "RectangleStart", "Setup", "encode_setup", "read_setup"]

Engine = Literal["reference", "fast"]  # what runs the law: agents.law.step, or agents.fastlaw
Mode = Literal["lockstep", "async"]
Angle = Annotated[float, Meta(ge=-1e3, le=1e3)]  # rad
Coordinate = Annotated[float, Meta(ge=-codec.MAX_COORD, le=codec.MAX_COORD)]  # m
Robots = Annotated[int, Meta(ge=1, le=codec.MAX_ROBOTS)]

_BOUND: Final = re.compile(r"Expected `\w+` [<>]")  # msgspec's words for a value out of range


class Clock(Struct, frozen=True, forbid_unknown_fields=True):
    """A robot's control clock.

    Attributes:
        rate: e_i: its period is T (1 + e_i).
        jitter: per-sample jitter, a fraction of T.
        key: the key of its jitter draws.
    """

    rate: Annotated[float, Meta(gt=-1, lt=1)] = 0.0
    jitter: BelowHalf = 0.0
    key: NonNegativeInt = 0  # a uint64 (msgspec refuses a bound past int64)


class RectangleStart(Struct, frozen=True, forbid_unknown_fields=True, tag="rectangle"):
    """The rectangle law's start (and its patterns'): its parameters, K_i(0), psi_i(0), phi_i(0).

    Attributes:
        law: the law's parameters, as the world's robots run them.
        K: K_i(0).
        heading: psi_i(0), rad.
        phi: phi_i(0), rad.
    """

    law: LawParams
    K: Count
    heading: Angle
    phi: Angle


class LawStart(Struct, frozen=True, forbid_unknown_fields=True, tag="law"):
    """A law of the user's own (`agents.lawapi`): its name, its parameters, where it starts.

    Attributes:
        spec: the law's name, "package.module:Name" (imported by the robot's process).
        values: its parameters from the config's `[law]` table.
        n: robots in the run.
        T: the period, s.
        vmax: the speed limit, m/s.
        r: the communication radius, m.
        x: the robot's start, m.
        y: the robot's start, m.
        heading: its heading at the start, rad.
    """

    spec: str
    values: dict[str, Any]
    n: Robots
    T: PositiveFloat
    vmax: PositiveFloat
    r: PositiveFloat
    x: Coordinate
    y: Coordinate
    heading: Angle

    def start(self, robot: int) -> Start:
        """What robot `robot` knows at its start."""
        return Start(robot, self.n, self.x, self.y, self.heading)


class Setup(Struct, frozen=True, forbid_unknown_fields=True):
    """What the world tells one robot before the run.

    Attributes:
        id: the robot it is for.
        mode: "lockstep" or "async".
        law: which law the robot runs, and its start.
        variant: which robot runs it (the paper's, or the robust one and its options).
        engine: what runs the rectangle law: "reference" or "fast" (compiled, bit for bit).
        phase: simulated s of its first sample, in [0, T).
        clock: its control clock.
        speed: simulated seconds per wall second.
        wall0: wall time of simulated 0 if the run has started (a restart), else 0.
    """

    id: NonNegativeInt
    mode: Mode
    law: RectangleStart | LawStart
    variant: Variant
    engine: Engine = "reference"
    phase: NonNegativeFloat = 0.0
    clock: Clock = Clock()
    speed: PositiveFloat = 1.0
    wall0: NonNegativeFloat = 0.0

    @property
    def T(self) -> float:
        """The period, s."""
        return self.law.law.T if isinstance(self.law, RectangleStart) else self.law.T

    @property
    def vmax(self) -> float:
        """The speed limit, m/s."""
        return self.law.law.vmax if isinstance(self.law, RectangleStart) else self.law.vmax

    @property
    def n(self) -> int:
        """Robots in the run."""
        return self.law.law.n if isinstance(self.law, RectangleStart) else self.law.n


def encode_setup(setup: Setup) -> bytes:
    """The wire form of a setup reply: a plain map in the codec's envelope."""
    return codec.encode_map(msgspec.to_builtins(setup))


def read_setup(data: bytes, robot: int) -> Setup:
    """Robot `robot`'s setup from the world's reply.

    Raises:
        Rejected: the reply is not a setup, or not this robot's: "oversize" or "type" for
            the envelope, "type" for a field of the wrong type, "range" for a value out of
            its range (the field named in the detail).
    """
    try:
        setup = msgspec.convert(codec.decode_map(data), Setup, strict=True)
    except msgspec.ValidationError as exc:
        text = str(exc)
        out_of_range = text.startswith("Invalid enum value") or _BOUND.match(text)
        raise Rejected("range" if out_of_range else "type", text) from None
    if setup.id != robot:
        raise Rejected("range", f"a setup for robot {setup.id}, not {robot}")
    if not setup.phase < setup.T:
        raise Rejected("range", f"phase {setup.phase} not in [0, T)")
    if isinstance(setup.law, RectangleStart):
        _check_law(setup.law)
    return setup


def _check_law(start: RectangleStart) -> None:
    """The ranges of the rectangle law's parameters.

    `agents.law` declares none: the law imports nothing but numbers.
    """
    p = start.law
    if not 1 <= p.n <= codec.MAX_ROBOTS or not 1 <= start.K <= p.n or p.settle_steps < 1:
        raise Rejected("range", "law.n, K or law.settle_steps")
    for f in fields(LawParams):
        value = getattr(p, f.name)
        if isinstance(value, float) and not (math.isfinite(value) and value >= 0):
            raise Rejected("range", f"law.{f.name} = {value}")
    if not (p.T > 0 and 0 < p.gain <= 1):
        raise Rejected("range", "law.T or law.gain")
