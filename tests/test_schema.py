"""transport.schema: a law's broadcast variables declared once, and the codec made from them.

The codec knows no law: here a law of another shape than the rectangle's (a count up to
n, a heading, a flag, an optional pair) goes through the same checks, by the same
reasons, the compiled decoder agreeing with the reference one.
"""

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.agents.wire import SHARED, STATE
from zenform.transport.codec import Rejected, StateCodec, StateMsg
from zenform.transport.errors import TransportError
from zenform.transport.schema import Bool, Float, Int, OptionalTuple, SharedSchema

N = 10
OTHER = StateCodec(
    SharedSchema(
        (
            ("count", Int(0, n_plus=0)),
            ("heading", Float(4.0)),
            ("ready", Bool()),
            ("pair", OptionalTuple((("a", Float(1e3)), ("id", Int(0, n_plus=-1))))),
        )
    )
)


def message(shared: tuple) -> StateMsg:
    return StateMsg(2, 5, 0.5, 1.0, -1.0, 0.0, 0.0, shared)


def verdict(decode, data: bytes) -> tuple:
    try:
        return ("accepted", decode(data, 2, N))
    except Rejected as exc:
        return ("rejected", exc.reason)


def test_a_law_of_its_own_shape_round_trips():
    for shared in [(3, -1.5, True, (2.5, 9)), (0, 4.0, False, None)]:
        msg = message(shared)
        assert OTHER.decode(OTHER.encode(msg), 2, N) == msg


@pytest.mark.parametrize(
    ("shared", "reason"),
    [
        ([11, 0.0, True, None], "range"),  # count above n
        ([-1, 0.0, True, None], "range"),
        ([3, 4.5, True, None], "range"),  # |heading| > 4
        ([3, math.nan, True, None], "nonfinite"),
        ([3, 0.0, 1, None], "type"),  # an int is not a bool
        ([True, 0.0, True, None], "type"),  # a bool is not an int
        ([3, 0.0, True, [1.0, 10]], "range"),  # pair.id above n - 1
        ([3, 0.0, True, [1.0]], "type"),
        ([3, 0.0, True], "type"),
    ],
)
def test_each_field_is_checked_by_its_declared_kind(shared, reason):
    obj = msgpack.unpackb(OTHER.encode(message((3, 0.0, True, None))))
    data = msgpack.packb({**obj, "s": shared}, use_bin_type=True)
    assert verdict(OTHER.decode, data) == ("rejected", reason)
    assert verdict(OTHER.reference, data) == ("rejected", reason)


_EDGES = [0, 1, N - 1, N, N + 1, -1, 4.0, 4.5, -4.0, True, False, None, "x", math.nan, 1e3,
          1e3 + 1, [], [1.0, 3], [1.0, N], [1.0]]  # fmt: skip
_VALUES = st.one_of(st.sampled_from(_EDGES), st.integers(-20, 20), st.floats(-10, 10))


@settings(max_examples=300, deadline=None)
@given(st.lists(_VALUES, min_size=3, max_size=5))
def test_the_compiled_and_the_reference_decoder_agree_on_any_shared_list(shared):
    obj = msgpack.unpackb(OTHER.encode(message((3, 0.0, True, None))))
    data = msgpack.packb({**obj, "s": shared}, use_bin_type=True)
    assert verdict(OTHER.decode, data) == verdict(OTHER.reference, data)


def test_the_rectangle_laws_schema_names_the_broadcasts_fields():
    assert SHARED.names == ("K", "psi", "phi", "xi", "N", "stage", "calm", "anchor",
                            "descending", "arrival", "w1", "w2")  # fmt: skip
    assert STATE.shared is SHARED


def test_a_schema_needs_unique_names():
    with pytest.raises(TransportError):
        SharedSchema((("a", Bool()), ("a", Bool())))
    with pytest.raises(TransportError):
        SharedSchema(())
