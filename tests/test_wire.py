"""agents.wire: the broadcasts built from the wire equal the dataclasses' own."""

from __future__ import annotations

import dataclasses

import numpy as np

from zenform.agents.neighbours import Heard
from zenform.agents.state import Broadcast, Relay
from zenform.agents.wire import _HEARD_FIELDS, SHARED, heard, shared_from_wire, shared_to_wire
from zenform.transport.codec import StateMsg


def _relay(rng: np.random.Generator) -> tuple[float, float, int] | None:
    if rng.random() < 0.3:
        return None
    return (float(rng.normal()), float(rng.normal()), int(rng.integers(0, 20)))


def _shared(rng: np.random.Generator) -> tuple:
    return (
        int(rng.integers(1, 9)), float(rng.normal()), float(rng.normal()),
        int(rng.integers(1, 9)), int(rng.integers(0, 50)), int(rng.integers(1, 3)),
        bool(rng.random() < 0.5), bool(rng.random() < 0.5), bool(rng.random() < 0.5),
        int(rng.integers(0, 9)), _relay(rng), _relay(rng),
    )  # fmt: skip


def test_the_fields_set_from_the_wire_are_the_dataclasses_fields_in_order() -> None:
    assert tuple(f.name for f in dataclasses.fields(Broadcast)) == SHARED.names
    assert tuple(f.name for f in dataclasses.fields(Heard)) == _HEARD_FIELDS
    for cls in (Broadcast, Relay, Heard):
        assert not hasattr(cls, "__post_init__")  # building without __init__ skips nothing


def test_a_broadcast_from_the_wire_equals_the_one_its_init_builds() -> None:
    rng = np.random.default_rng(13)
    for _ in range(500):
        s = _shared(rng)
        fast = shared_from_wire(s)
        w1, w2 = (None if w is None else Relay(*w) for w in s[10:])
        slow = Broadcast(*s[:10], w1, w2)
        assert type(fast) is Broadcast and fast == slow and hash(fast) == hash(slow)
        assert shared_to_wire(fast) == s
        assert dataclasses.replace(fast, K=fast.K + 1).K == slow.K + 1  # the law's replace
        msg = StateMsg(3, 7, 0.25, *rng.normal(size=4).tolist(), s)
        h = heard(msg)
        assert type(h) is Heard
        assert h == Heard(3, 7, 0.25, msg.x, msg.y, msg.vx, msg.vy, slow)
