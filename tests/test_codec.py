import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.agents.state import Broadcast, Relay
from zenform.agents.wire import STATE, shared_from_wire, shared_to_wire
from zenform.transport import codec
from zenform.transport.codec import (
    CommandMsg,
    ControlMsg,
    PoseMsg,
    RejectCounter,
    Rejected,
    StateMsg,
)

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
    back = STATE.decode(STATE.encode(msg), 3, N)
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
    inner = STATE.encode(state())
    batch = codec.decode_delivery(codec.encode_delivery(1, 9, 0.9, [(3, inner)]), 1, N)
    assert batch.messages == ((3, inner),)


def tamper(msg: StateMsg, **fields) -> bytes:
    obj = msgpack.unpackb(STATE.encode(msg))
    obj.update(fields)
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"", "malformed"),
        (b"\xc1", "malformed"),  # a byte msgpack never uses
        (STATE.encode(state())[:-3], "malformed"),  # truncated
        (STATE.encode(state()) + b"\x00", "malformed"),  # trailing bytes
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
    assert reason(STATE.decode, data, 3, N) == expected


def test_key_naming_no_robot_of_the_run():
    assert reason(STATE.decode, STATE.encode(state(id=20)), 20, N) == "unknown_id"


def test_missing_field():
    obj = msgpack.unpackb(STATE.encode(state()))
    del obj["x"]
    assert reason(STATE.decode, msgpack.packb(obj), 3, N) == "type"


def test_delivery_with_a_bad_entry_is_rejected():
    good = STATE.encode(state())
    for entries in ([[3]], [[3, "text"]], [[99, good]], "x"):
        data = codec.encode_map({"id": 1, "k": 0, "t": 0.0, "m": entries})
        assert reason(codec.decode_delivery, data, 1, N) in ("type", "range")


def test_control_rejects_unknown_command_and_bad_speed():
    assert reason(codec.decode_control, codec.encode_map({"cmd": "explode"})) == "range"
    assert reason(codec.decode_control, codec.encode_map({"cmd": "start", "speed": 0})) == "range"


@given(st.binary(max_size=300))
def test_random_bytes_never_raise_anything_but_rejected(data):
    for decode, args in (
        (STATE.decode, (3, N)),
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
    assert codec.decode_counted(STATE.decode, counter, b"", 3, N) is None
    assert codec.decode_counted(STATE.decode, counter, b"\xc1", 3, N) is None
    ok = codec.decode_counted(STATE.decode, counter, STATE.encode(state()), 3, N)
    assert ok is not None
    assert counter.as_dict() == {"malformed": 2} and counter.total == 2


# The fast path (compiled schema) against the reference decoder (msgpack + Python checks):
# on any map, both accept the same message or both reject it for the same reason.

_EDGES = [0, 1, 2, 3, 5, N - 1, N, N + 1, N + 2, -1, 1 << 62, (1 << 62) + 1, True, False,
          1e3, 1e3 + 1, 1e4, 1e4 + 1, 1e7, -1e7 - 1, 1e12, 1e13, math.nan, -math.inf, None,
          "1", b"1", msgpack.ExtType(1, b"x"), [], {}]  # fmt: skip
_ANY = st.one_of(
    st.sampled_from(_EDGES),
    st.sampled_from(_EDGES),  # twice: the edges are what tells two checks apart
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(),
    st.text(max_size=3),
    st.binary(max_size=3),
    st.lists(st.sampled_from(_EDGES), max_size=4),
    st.dictionaries(st.sampled_from(["malformed", "rate", "bogus"]), st.sampled_from(_EDGES)),
)


def _verdict(decode, data, *args):
    try:
        return ("accepted", decode(data, *args))
    except Rejected as exc:
        return ("rejected", exc.reason)


def _mutated(base: dict, data) -> bytes:
    obj = dict(base)
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from([*base, "v", "id", "zz"]))
        if data.draw(st.booleans()) and key in obj:
            del obj[key]
        elif key == "s" and data.draw(st.booleans()):
            shared = list(obj.get("s") or base["s"])
            shared[data.draw(st.integers(0, len(shared) - 1))] = data.draw(_ANY)
            obj["s"] = shared
        elif key == "m" and data.draw(st.booleans()):
            obj["m"] = [[data.draw(_ANY), data.draw(_ANY)]]
        else:
            obj[key] = data.draw(_ANY)
    return msgpack.packb(obj, use_bin_type=True)


_BASES = {
    "state": (STATE.decode, STATE.reference,
              msgpack.unpackb(STATE.encode(state(rejected={"stale": 1}, failsafe=True)))),
    "delivery": (codec.decode_delivery, codec._reference_delivery,
                 msgpack.unpackb(codec.encode_delivery(3, 9, 0.9, [(4, b"x")], pose=(1.0, 2.0),
                                                       velocity=(0.5, 0.0)))),
    "pose": (codec.decode_pose, codec._reference_pose,
             msgpack.unpackb(codec.encode_pose(PoseMsg(3, 5, 0.5, 1.0, -1.0, 0.2, 0.1)))),
    "command": (codec.decode_command, codec._reference_command,
                msgpack.unpackb(codec.encode_command(CommandMsg(3, 9, 0.25, -0.5)))),
}  # fmt: skip


@pytest.mark.parametrize("kind", list(_BASES))
@settings(max_examples=200, deadline=None)
@given(data=st.data(), key_id=st.sampled_from([3, 3, 3, 4, N]))
def test_fast_path_and_reference_decoder_agree(kind, data, key_id):
    fast, reference, base = _BASES[kind]
    payload = _mutated(base, data)
    assert _verdict(fast, payload, key_id, N) == _verdict(reference, payload, key_id, N)


@pytest.mark.parametrize("kind", list(_BASES))
def test_the_fast_path_takes_every_message_the_encoders_write(kind):
    fast, _, base = _BASES[kind]
    raw = msgpack.packb(base, use_bin_type=True)
    wire = {"state": STATE.decoder, "delivery": codec._delivery_decoder,
            "pose": codec._pose_decoder, "command": codec._command_decoder}[kind]  # fmt: skip
    wire.decode(raw)  # raises if the compiled schema would send good messages the slow way
    assert _verdict(fast, raw, 3, N)[0] == "accepted"


def _single_changes(base: dict):
    """Every message one change away from `base`: a field dropped, or set to an edge."""
    for key in [*base, "zz"]:
        yield {k: v for k, v in base.items() if k != key}
        for edge in _EDGES:
            yield {**base, key: edge}
    for key in ("s", "m"):
        for i, _ in enumerate(base.get(key, [])):
            for edge in _EDGES:
                inner = list(base[key])
                inner[i] = edge
                yield {**base, key: inner}
    for i, relay in enumerate(base.get("s", [])):
        for j in range(len(relay) if isinstance(relay, list) else 0):
            for edge in _EDGES:
                shared, changed = list(base["s"]), list(relay)
                changed[j] = edge
                shared[i] = changed
                yield {**base, "s": shared}
    for entry in base.get("m", []):
        for j in range(2):
            for edge in _EDGES:
                changed = list(entry)
                changed[j] = edge
                yield {**base, "m": [changed]}


@pytest.mark.parametrize("kind", list(_BASES))
def test_fast_path_and_reference_agree_on_every_single_change(kind):
    fast, reference, base = _BASES[kind]
    for obj in _single_changes(base):
        payload = msgpack.packb(obj, use_bin_type=True)
        for key_id in (3, 4, N):
            got, want = _verdict(fast, payload, key_id, N), _verdict(reference, payload, key_id, N)
            assert got == want, obj
