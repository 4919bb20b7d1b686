"""The law's dataclasses to and from the wire's plain values (transport.codec).

`SHARED` declares the rectangle law's broadcast variables for the wire: their order,
types and ranges, from which `STATE` (the codec of its broadcasts) checks every one.
"""

from __future__ import annotations

from typing import Final

from zenform.agents.neighbours import Heard
from zenform.agents.state import STAGE_LINE, STAGE_RECTANGLE, Broadcast, Relay
from zenform.transport.codec import MAX_COORD, StateCodec, StateMsg
from zenform.transport.schema import Bool, Float, Int, OptionalTuple, SharedSchema

MAX_ANGLE: Final = 1e3  # rad: psi and phi
MAX_SEQ: Final = 1 << 62

# Relayed offsets (w1, w2): dq, dc in m, hops at most n + 1 (agents.state.Relay).
_OFFSETS: Final = OptionalTuple(
    (("dq", Float(MAX_COORD)), ("dc", Float(MAX_COORD)), ("hops", Int(0, n_plus=1)))
)
SHARED: Final = SharedSchema(
    (
        ("K", Int(1, n_plus=0)),
        ("psi", Float(MAX_ANGLE)),
        ("phi", Float(MAX_ANGLE)),
        ("xi", Int(1, n_plus=0)),
        ("N", Int(0, n_plus=0)),
        ("stage", Int(STAGE_LINE, STAGE_RECTANGLE)),
        ("calm", Bool()),
        ("anchor", Bool()),
        ("descending", Bool()),
        ("arrival", Int(0, MAX_SEQ)),
        ("w1", _OFFSETS),
        ("w2", _OFFSETS),
    )
)
STATE: Final = StateCodec(SHARED)  # the rectangle law's broadcasts on the wire

Shared = tuple[
    int, float, float, int, int, int, bool, bool, bool, int,
    tuple[float, float, int] | None, tuple[float, float, int] | None,
]  # the codec's tuple of a Broadcast, in SHARED's order  # fmt: skip


def _relay_out(relay: Relay | None) -> tuple[float, float, int] | None:
    return None if relay is None else (relay.dq, relay.dc, relay.hops)


# A frozen dataclass's __init__ sets every field through object.__setattr__, by name:
# ≈ 0.3 µs a field, 4 µs a Broadcast, and a robot decodes ≈ 9 a period. Its slots'
# own descriptors set the same fields at a fraction of that; the object is the same
# (tests/test_wire.py). Only for what came off the wire, already checked by the codec.
_new = object.__new__
_set_dq, _set_dc, _set_hops = (Relay.__dict__[f].__set__ for f in ("dq", "dc", "hops"))
(
    _set_K, _set_psi, _set_phi, _set_xi, _set_N, _set_stage, _set_calm, _set_anchor,
    _set_descending, _set_arrival, _set_w1, _set_w2,
) = (Broadcast.__dict__[f].__set__ for f in SHARED.names)  # fmt: skip
_HEARD_FIELDS = ("id", "seq", "t", "x", "y", "vx", "vy", "shared")
_set_id, _set_seq, _set_t, _set_x, _set_y, _set_vx, _set_vy, _set_shared = (
    Heard.__dict__[f].__set__ for f in _HEARD_FIELDS
)


def _relay_in(value: tuple[float, float, int] | None) -> Relay | None:
    if value is None:
        return None
    relay = _new(Relay)
    _set_dq(relay, value[0])
    _set_dc(relay, value[1])
    _set_hops(relay, value[2])
    return relay


def shared_to_wire(b: Broadcast) -> Shared:
    """A Broadcast as the codec's fixed-order tuple."""
    return (
        b.K, b.psi, b.phi, b.xi, b.N, b.stage, b.calm, b.anchor, b.descending, b.arrival,
        _relay_out(b.w1), _relay_out(b.w2),
    )  # fmt: skip


def shared_from_wire(s: Shared) -> Broadcast:
    """The codec's fixed-order tuple as a Broadcast."""
    K, psi, phi, xi, N, stage, calm, anchor, descending, arrival, w1, w2 = s
    b = _new(Broadcast)
    _set_K(b, K)
    _set_psi(b, psi)
    _set_phi(b, phi)
    _set_xi(b, xi)
    _set_N(b, N)
    _set_stage(b, stage)
    _set_calm(b, calm)
    _set_anchor(b, anchor)
    _set_descending(b, descending)
    _set_arrival(b, arrival)
    _set_w1(b, _relay_in(w1))
    _set_w2(b, _relay_in(w2))
    return b


def heard(msg: StateMsg) -> Heard:
    """A decoded broadcast as the neighbour table keeps it."""
    h = _new(Heard)
    _set_id(h, msg.id)
    _set_seq(h, msg.seq)
    _set_t(h, msg.t)
    _set_x(h, msg.x)
    _set_y(h, msg.y)
    _set_vx(h, msg.vx)
    _set_vy(h, msg.vy)
    _set_shared(h, shared_from_wire(msg.shared))
    return h


class RectangleWire:
    """The rectangle law's `agents.lawwire.Wire`: `STATE` and the conversions above."""

    codec: Final = STATE

    def to_wire(self, shared: Broadcast) -> Shared:
        """`shared_to_wire`."""
        return shared_to_wire(shared)

    def from_wire(self, values: Shared) -> Broadcast:
        """`shared_from_wire`."""
        return shared_from_wire(values)

    def heard(self, msg: StateMsg) -> Heard:
        """`heard`."""
        return heard(msg)


RECTANGLE_WIRE: Final = RectangleWire()
