"""A law's broadcasts on the wire: its codec, and its broadcast to and from plain values.

The robot's process and the world encode and decode every broadcast through one `Wire`:
the rectangle law's is `agents.wire.RECTANGLE_WIRE` (its fast, hand-made conversions);
any other law's is `LawWire`, from the law's own `schema`, `to_wire` and `from_wire`.
"""

from __future__ import annotations

from typing import Any, Protocol

from zenform.agents.lawapi import Law
from zenform.agents.neighbours import Heard
from zenform.transport.codec import StateCodec, StateMsg


class Wire(Protocol):
    """How a law's broadcasts travel."""

    @property
    def codec(self) -> StateCodec:
        """The strict codec of its broadcasts (`transport.codec.StateCodec`)."""
        ...

    def to_wire(self, shared: Any) -> tuple[Any, ...]:
        """A broadcast as the codec's tuple."""
        ...

    def from_wire(self, values: Any) -> Any:
        """The codec's tuple as a broadcast."""
        ...

    def heard(self, msg: StateMsg) -> Heard:
        """A decoded message as the neighbour table keeps it."""
        ...


class LawWire:
    """The wire of a law of the `agents.lawapi.Law` interface.

    Args:
        law: the law.
    """

    def __init__(self, law: Law) -> None:
        self.law = law
        self.codec = StateCodec(law.schema)

    def to_wire(self, shared: Any) -> tuple[Any, ...]:
        """The law's `to_wire`."""
        return self.law.to_wire(shared)

    def from_wire(self, values: Any) -> Any:
        """The law's `from_wire`."""
        return self.law.from_wire(tuple(values))

    def heard(self, msg: StateMsg) -> Heard:
        """A decoded message, its broadcast the law's own."""
        shared = self.law.from_wire(tuple(msg.shared))
        return Heard(msg.id, msg.seq, msg.t, msg.x, msg.y, msg.vx, msg.vy, shared)
