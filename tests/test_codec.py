import math

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.state import Broadcast, Relay
from agents.wire import shared_from_wire, shared_to_wire
from transport import codec
from transport.codec import CommandMsg, ControlMsg, PoseMsg, RejectCounter, Rejected, StateMsg

N = 14


def state(**changes) -> StateMsg:
    shared = shared_to_wire(
        Broadcast(K=6, psi=0.3, phi=1.2, xi=2, N=5, stage=2, calm=True, anchor=False,
                  descending=True, arrival=3, w1=Relay(1.5, -0.25, 2), w2=None)
    )  # fmt: skip
    fields = dict(id=3, seq=17, t=1.7, x=0.5, y=-2.0, vx=0.1, vy=0.2, shared=shared, late=0.001)
    fields.update(changes)
    return StateMsg(**fields)


def reason(decode, data, *args) -> str:
    with pytest.raises(Rejected) as info:
        decode(data, *args)
    return info.value.reason


def test_state_round_trips_exactly():
    msg = state(rejected={"malformed": 2}, failsafe=True)
    back = codec.decode_state(codec.encode_state(msg), 3, N)
    assert back == msg
    assert shared_from_wire(back.shared) == shared_from_wire(msg.shared)


@given(st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6))
def test_floats_survive_bit_for_bit(x):
    back = codec.decode_pose(codec.encode_pose(PoseMsg(2, 5, 0.5, x, -x)), 2, N)
    assert back.x == x and back.y == -x


def test_other_messages_round_trip():
    cmd = CommandMsg(4, 9, 0.25, -0.5)
    assert codec.decode_command(codec.encode_command(cmd), 4, N) == cmd
    ctl = ControlMsg("start", wall0=1.7e9, speed=2.0)
    assert codec.decode_control(codec.encode_control(ctl)) == ctl
    inner = codec.encode_state(state())
    batch = codec.decode_delivery(codec.encode_delivery(1, 9, 0.9, [(3, inner)]), 1, N)
    assert batch.messages == ((3, inner),)


def tamper(msg: StateMsg, **fields) -> bytes:
    obj = msgpack.unpackb(codec.encode_state(msg))
    obj.update(fields)
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"", "malformed"),
        (b"\xc1", "malformed"),  # a byte msgpack never uses
        (codec.encode_state(state())[:-3], "malformed"),  # truncated
        (codec.encode_state(state()) + b"\x00", "malformed"),  # trailing bytes
        (msgpack.packb([1, 2, 3]), "type"),
        (msgpack.packb(7), "type"),
        (msgpack.packb({"seq": 1}), "schema"),
        (tamper(state(), v=2), "schema"),
        (tamper(state(), v="1"), "schema"),
        (tamper(state(), x="0.5"), "type"),
        (tamper(state(), seq=1.5), "type"),
        (tamper(state(), seq=True), "type"),
        (tamper(state(), x=math.nan), "nonfinite"),
        (tamper(state(), vy=-math.inf), "nonfinite"),
        (tamper(state(), x=1e300), "range"),
        (tamper(state(), seq=-1), "range"),
        (tamper(state(), s=[0, 0.0, 0.0, 1, 0, 1, False, False, False, 0, None, None]), "range"),
        (tamper(state(), s=[6, 0.0, 0.0, 1, 0, 3, False, False, False, 0, None, None]), "range"),
        (tamper(state(), s=[6, 0.0]), "type"),
        (tamper(state(), id=5), "id_mismatch"),
        (tamper(state(), rej={"bogus": 1}), "range"),
        (b"\x00" * (codec.MAX_STATE_BYTES + 1), "oversize"),
    ],
)
def test_bad_broadcasts_are_rejected_by_reason(data, expected):
    assert reason(codec.decode_state, data, 3, N) == expected


def test_key_naming_no_robot_of_the_run():
    assert reason(codec.decode_state, codec.encode_state(state(id=20)), 20, N) == "unknown_id"


def test_missing_field():
    obj = msgpack.unpackb(codec.encode_state(state()))
    del obj["x"]
    assert reason(codec.decode_state, msgpack.packb(obj), 3, N) == "type"


def test_delivery_with_a_bad_entry_is_rejected():
    good = codec.encode_state(state())
    for entries in ([[3]], [[3, "text"]], [[99, good]], "x"):
        data = codec.encode_map({"id": 1, "k": 0, "t": 0.0, "m": entries})
        assert reason(codec.decode_delivery, data, 1, N) in ("type", "range")


def test_control_rejects_unknown_command_and_bad_speed():
    assert reason(codec.decode_control, codec.encode_map({"cmd": "explode"})) == "range"
    assert reason(codec.decode_control, codec.encode_map({"cmd": "start", "speed": 0})) == "range"


@given(st.binary(max_size=300))
def test_random_bytes_never_raise_anything_but_rejected(data):
    for decode, args in (
        (codec.decode_state, (3, N)),
        (codec.decode_pose, (3, N)),
        (codec.decode_command, (3, N)),
        (codec.decode_delivery, (3, N)),
    ):
        try:
            decode(data, *args)
        except Rejected as exc:
            assert exc.reason in codec.REASONS


def test_decode_counted_counts_and_returns_none():
    counter = RejectCounter()
    assert codec.decode_counted(codec.decode_state, counter, b"", 3, N) is None
    assert codec.decode_counted(codec.decode_state, counter, b"\xc1", 3, N) is None
    ok = codec.decode_counted(codec.decode_state, counter, codec.encode_state(state()), 3, N)
    assert ok is not None
    assert counter.as_dict() == {"malformed": 2} and counter.total == 2
