"""The law's dataclasses to and from the wire's plain values (transport.codec)."""

from __future__ import annotations

from agents.law import ANCHORS, GAMMAS, ROW_CHANGES, LawParams
from agents.neighbours import Heard
from agents.state import Broadcast, Relay
from transport.codec import Shared, StateMsg


def _relay_out(relay: Relay | None) -> tuple[float, float, int] | None:
    return None if relay is None else (relay.dq, relay.dc, relay.hops)


def _relay_in(value: tuple[float, float, int] | None) -> Relay | None:
    return None if value is None else Relay(*value)


def shared_to_wire(b: Broadcast) -> Shared:
    """A Broadcast as the codec's fixed-order tuple."""
    return (
        b.K, b.psi, b.phi, b.xi, b.N, b.stage, b.calm, b.anchor, b.descending, b.arrival,
        _relay_out(b.w1), _relay_out(b.w2),
    )  # fmt: skip


def shared_from_wire(s: Shared) -> Broadcast:
    """The codec's fixed-order tuple as a Broadcast."""
    K, psi, phi, xi, N, stage, calm, anchor, descending, arrival, w1, w2 = s
    return Broadcast(
        K, psi, phi, xi, N, stage, calm, anchor, descending, arrival, _relay_in(w1), _relay_in(w2)
    )


def heard(msg: StateMsg) -> Heard:
    """A decoded broadcast as the neighbour table keeps it."""
    return Heard(msg.id, msg.seq, msg.t, msg.x, msg.y, msg.vx, msg.vy, shared_from_wire(msg.shared))


LAW_FIELDS = (
    "n", "s1", "s2", "T", "v0", "vmax", "settle_steps", "settle_tol", "phi_tol", "cross_tol",
    "gain", "r",
)  # keep_count and keep_connected travel with the variant  # fmt: skip
LAW_READINGS = {"anchor": ANCHORS, "gamma": GAMMAS, "row_change": ROW_CHANGES}  # name: choices


def law_to_wire(p: LawParams) -> dict[str, float | int | str]:
    """LawParams as a plain map (the world's setup reply)."""
    return {name: getattr(p, name) for name in (*LAW_FIELDS, *LAW_READINGS)}
