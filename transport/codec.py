"""The msgpack wire format: one schema version, strict decoding, rejection by reason.

Every message is a msgpack map with ``"v"`` (the schema version) and short field names.
Decoding checks, in order: the size (before msgpack sees a byte), msgpack itself, the
version, the types of every field, that floats are finite, that values are in range, and
that any ``"id"`` in the payload equals the id in the key it arrived on (the key wins:
a payload naming another robot is dropped). A failure raises `Rejected` with one of
`REASONS`; receivers count it and drop the message (`RejectCounter`), never letting it
reach their loop.

The shared coordination variables travel as a fixed-order list, whose fields, types and
ranges the law declares (`transport.schema.SharedSchema`; the rectangle law's is
`agents.wire.SHARED`): a `StateCodec` made from that declaration encodes and decodes
broadcasts, so this package knows nothing of the law.

Two decoders, one verdict. The messages of every period (broadcast, delivery, pose,
command) are decoded first by a compiled schema (msgspec Structs, strict: no bool for
an int, no string for a number, every range that does not depend on the run's size),
which takes ~1-2 µs a broadcast; the checks that depend on the run (ids, counts up to
n) follow in Python. Anything that schema refuses goes to the reference decoder
(msgpack plus the checks above, in that order, ~10x slower), which names the reason,
or accepts it: what it accepts is what is accepted, so the fast path only ever makes
good messages cheaper (tests/test_codec.py checks the two agree on random maps). The
encoders write the same msgpack maps with msgspec.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any, Final, Literal, TypeVar

import msgpack
import msgspec
from msgspec import UNSET, Meta, UnsetType

from zenform.transport.schema import Bool, Float, OptionalTuple, Scalar, SharedSchema

SCHEMA: Final = 1
MAX_STATE_BYTES: Final = 4096  # one broadcast; a real one is ~150 bytes
MAX_SMALL_BYTES: Final = 1024  # pose, command, control
MAX_DELIVERY_BYTES: Final = 1 << 20  # a batch of up to a few thousand broadcasts
MAX_SETUP_BYTES: Final = 1 << 16
MAX_COORD: Final = 1e7  # m; no position or offset is larger
MAX_SPEED: Final = 1e4  # m/s; commands are clipped to vmax by the world anyway
MAX_ROBOTS: Final = 1 << 20

REASONS: Final = (
    "oversize",  # larger than the message kind allows
    "malformed",  # not one msgpack value
    "schema",  # no or unknown schema version
    "type",  # not the expected kind, a missing field or a field of the wrong type
    "nonfinite",  # NaN or infinity
    "range",  # a value outside its range
    "id_mismatch",  # the payload names a robot other than its key
    "unknown_id",  # a key naming no robot of the run
    "stale",  # a well-formed message for a step that is not the current one
    "overflow",  # arrived faster than the receiver's queue could hold
    "rate",  # a robot sent far more than one message a sample: the world drops the excess
)


class Rejected(Exception):
    """A message failed decoding; `reason` is one of `REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class RejectCounter:
    """Counts rejected messages by reason."""

    def __init__(self) -> None:
        self.counts: collections.Counter[str] = collections.Counter()

    def add(self, reason: str, count: int = 1) -> None:
        """Count `count` messages rejected for `reason`."""
        self.counts[reason] += count

    @property
    def total(self) -> int:
        """Messages rejected so far."""
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        """The counts, by reason, omitting zeros."""
        return {k: v for k, v in sorted(self.counts.items()) if v}


_M = TypeVar("_M")


def decode_counted(decode: Callable[..., _M], counter: RejectCounter, *args: Any) -> _M | None:
    """`decode(*args)`, or None with the reason counted if it is rejected."""
    try:
        return decode(*args)
    except Rejected as exc:
        counter.add(exc.reason)
        return None


# --------------------------------------------------------------------------- messages

class StateMsg(msgspec.Struct, frozen=True):
    """A robot's broadcast: what its neighbours receive.

    Attributes:
        id: the sender (from the key).
        seq: the sender's step number, 0, 1, 2, ...
        t: simulated time of the step, s.
        x: the position it believes it is at, m.
        y: the position it believes it is at, m.
        vx: its velocity command, m/s.
        vy: its velocity command, m/s.
        shared: its coordination variables, in the order of its law's `SharedSchema`.
        late: how late its step started against its own schedule, s.
        rejected: what it has rejected so far, by reason.
        failsafe: it is holding still because it lost its pose.
    """

    id: int
    seq: int
    t: float
    x: float
    y: float
    vx: float
    vy: float
    shared: tuple[Any, ...]
    late: float = 0.0
    rejected: Mapping[str, int] | None = None
    failsafe: bool = False


class CommandMsg(msgspec.Struct, frozen=True):
    """A robot's velocity command for step `k` (m/s)."""

    id: int
    k: int
    vx: float
    vy: float


class PoseMsg(msgspec.Struct, frozen=True):
    """A robot's own pose at simulated time `t`, and the velocity the world applies."""

    id: int
    k: int
    t: float
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0


class DeliveryMsg(msgspec.Struct, frozen=True):
    """The broadcasts that reached robot `id`: (sender, encoded StateMsg) pairs.

    It may also carry the robot's own position at t (`pose`) and the velocity the world
    applies to it (`velocity`, async runs).
    """

    id: int
    k: int
    t: float
    messages: tuple[tuple[int, bytes], ...]
    pose: tuple[float, float] | None = None
    velocity: tuple[float, float] = (0.0, 0.0)


class ControlMsg(msgspec.Struct, frozen=True):
    """The world's announcement to every robot.

    Attributes:
        command: ``"start"`` or ``"stop"``.
        wall0: wall-clock time (Unix seconds) at simulated time 0.
        speed: simulated seconds per wall-clock second.
        reason: why the run stops.
    """

    command: str
    wall0: float = 0.0
    speed: float = 1.0
    reason: str = ""


CONTROL_COMMANDS: Final = ("start", "stop")


# --------------------------------------------------------------------------- wire schema

MAX_SEQ: Final = 1 << 62
MAX_TIME: Final = 1e12  # s

_Seq = Annotated[int, Meta(ge=0, le=MAX_SEQ)]
_Time = Annotated[float, Meta(ge=-MAX_TIME, le=MAX_TIME)]
_Coord = Annotated[float, Meta(ge=-MAX_COORD, le=MAX_COORD)]
_Speed = Annotated[float, Meta(ge=-MAX_SPEED, le=MAX_SPEED)]
_Count = Annotated[int, Meta(ge=0)]  # at most n: checked once n is known
_Reason = Literal[REASONS]  # type: ignore[valid-type]


class _DeliveryWire(msgspec.Struct, frozen=True, omit_defaults=True, forbid_unknown_fields=True):
    v: Literal[1]
    k: _Seq
    t: _Time
    m: list[tuple[_Count, bytes]]
    id: int | UnsetType = UNSET
    x: _Coord | UnsetType = UNSET
    y: _Coord | UnsetType = UNSET
    vx: _Speed = 0.0
    vy: _Speed = 0.0


class _PoseWire(msgspec.Struct, frozen=True, omit_defaults=True, forbid_unknown_fields=True):
    v: Literal[1]
    k: _Seq
    t: _Time
    x: _Coord
    y: _Coord
    id: int | UnsetType = UNSET
    vx: _Speed = 0.0
    vy: _Speed = 0.0


class _CommandWire(msgspec.Struct, frozen=True, omit_defaults=True, forbid_unknown_fields=True):
    v: Literal[1]
    k: _Seq
    vx: _Speed
    vy: _Speed
    id: int | UnsetType = UNSET


_delivery_decoder: Final = msgspec.msgpack.Decoder(_DeliveryWire)
_pose_decoder: Final = msgspec.msgpack.Decoder(_PoseWire)
_command_decoder: Final = msgspec.msgpack.Decoder(_CommandWire)
_encoder: Final = msgspec.msgpack.Encoder()


# --------------------------------------------------------------------------- encoding


def _pack(obj: Mapping[str, Any]) -> bytes:
    """Rare messages and free-form maps: plain msgpack, numpy scalars refused as before."""
    return msgpack.packb({"v": SCHEMA, **obj}, use_bin_type=True)


def encode_command(msg: CommandMsg) -> bytes:
    """The wire form of a velocity command."""
    return _encoder.encode(_CommandWire(SCHEMA, msg.k, msg.vx, msg.vy, id=msg.id))


def encode_pose(msg: PoseMsg) -> bytes:
    """The wire form of a pose (its velocity always written: a pose is one message)."""
    return _pack(
        {"id": msg.id, "k": msg.k, "t": msg.t, "x": msg.x, "y": msg.y, "vx": msg.vx, "vy": msg.vy}
    )


def encode_delivery(
    robot: int,
    k: int,
    t: float,
    messages: list[tuple[int, bytes]],
    pose: Sequence[float] | None = None,
    velocity: Sequence[float] | None = None,
) -> bytes:
    """The wire form of a batch of deliveries to `robot` (payloads are passed through).

    `pose`, the robot's own (x, y) at t, rides along (one message a step), and in async
    runs `velocity`, the (vx, vy) the world applies to it.
    """
    body: dict[str, Any] = {"v": SCHEMA, "id": robot, "k": k, "t": t, "m": messages}
    if pose is not None:
        body["x"], body["y"] = float(pose[0]), float(pose[1])
    if velocity is not None:
        body["vx"], body["vy"] = float(velocity[0]), float(velocity[1])
    return _encoder.encode(body)


def encode_control(msg: ControlMsg) -> bytes:
    """The wire form of a control announcement."""
    return _pack({"cmd": msg.command, "wall0": msg.wall0, "speed": msg.speed, "reason": msg.reason})


def encode_map(obj: Mapping[str, Any]) -> bytes:
    """The wire form of a free-form map (setup and snapshot replies)."""
    return _pack(obj)


# --------------------------------------------------------------------------- decoding


def _unpack(data: bytes, max_bytes: int) -> dict[str, Any]:
    """Size check, msgpack, schema version: the envelope of every message."""
    if len(data) > max_bytes:
        raise Rejected("oversize", f"{len(data)} bytes > {max_bytes}")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_array_len=max_bytes,
            max_map_len=max_bytes,
            max_ext_len=0,
        )
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise Rejected("malformed", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise Rejected("type", "not a map")
    version = obj.get("v")
    if type(version) is not int or version != SCHEMA:
        raise Rejected("schema", f"version {version!r}, expected {SCHEMA}")
    return obj


def _field(obj: Mapping[str, Any], key: str) -> Any:
    try:
        return obj[key]
    except KeyError:
        raise Rejected("type", f"missing {key!r}") from None


def _int(value: Any, name: str, lo: int, hi: int) -> int:
    if type(value) is not int:  # bool is not an int here
        raise Rejected("type", f"{name} is not an int")
    if not lo <= value <= hi:
        raise Rejected("range", f"{name} = {value} not in [{lo}, {hi}]")
    return value


def _float(value: Any, name: str, bound: float) -> float:
    if type(value) is int:
        value = float(value)
    elif type(value) is not float:
        raise Rejected("type", f"{name} is not a number")
    if not math.isfinite(value):
        raise Rejected("nonfinite", name)
    if abs(value) > bound:
        raise Rejected("range", f"|{name}| > {bound}")
    return value


def _bool(value: Any, name: str) -> bool:
    if type(value) is not bool:
        raise Rejected("type", f"{name} is not a bool")
    return value


def _id(obj: Mapping[str, Any], key_id: int, n: int) -> int:
    """The payload's id, which must equal the key's (the key wins; a mismatch is dropped)."""
    if not 0 <= key_id < n:
        raise Rejected("unknown_id", f"key names robot {key_id}, the run has {n}")
    if "id" in obj and obj["id"] != key_id:
        raise Rejected("id_mismatch", f"payload id {obj['id']!r} on robot {key_id}'s key")
    return key_id


def _rejections(value: Any) -> dict[str, int] | None:
    if value is None:
        return None
    if type(value) is not dict or len(value) > len(REASONS):
        raise Rejected("type", "rej is not a map of reasons")
    out = {}
    for reason, count in value.items():
        if reason not in REASONS:
            raise Rejected("range", f"unknown reason {reason!r}")
        out[reason] = _int(count, f"rej.{reason}", 0, 1 << 62)
    return out


def _reference_command(data: bytes, key_id: int, n: int) -> CommandMsg:
    """`decode_command` by msgpack and Python checks."""
    obj = _unpack(data, MAX_SMALL_BYTES)
    return CommandMsg(
        id=_id(obj, key_id, n),
        k=_int(_field(obj, "k"), "k", 0, 1 << 62),
        vx=_float(_field(obj, "vx"), "vx", MAX_SPEED),
        vy=_float(_field(obj, "vy"), "vy", MAX_SPEED),
    )


def _reference_pose(data: bytes, key_id: int, n: int) -> PoseMsg:
    """`decode_pose` by msgpack and Python checks."""
    obj = _unpack(data, MAX_SMALL_BYTES)
    return PoseMsg(
        id=_id(obj, key_id, n),
        k=_int(_field(obj, "k"), "k", 0, 1 << 62),
        t=_float(_field(obj, "t"), "t", 1e12),
        x=_float(_field(obj, "x"), "x", MAX_COORD),
        y=_float(_field(obj, "y"), "y", MAX_COORD),
        vx=_float(obj.get("vx", 0.0), "vx", MAX_SPEED),
        vy=_float(obj.get("vy", 0.0), "vy", MAX_SPEED),
    )


def _reference_delivery(data: bytes, key_id: int, n: int) -> DeliveryMsg:
    """`decode_delivery` by msgpack and Python checks."""
    obj = _unpack(data, MAX_DELIVERY_BYTES)
    raw = _field(obj, "m")
    if type(raw) is not list:
        raise Rejected("type", "m is not a list")
    messages = []
    for entry in raw:
        if type(entry) is not list or len(entry) != 2 or type(entry[1]) is not bytes:
            raise Rejected("type", "a delivery is not [sender, payload]")
        messages.append((_int(entry[0], "sender", 0, n - 1), entry[1]))
    pose = None
    if "x" in obj or "y" in obj:
        pose = (
            _float(_field(obj, "x"), "x", MAX_COORD),
            _float(_field(obj, "y"), "y", MAX_COORD),
        )
    velocity = (
        _float(obj.get("vx", 0.0), "vx", MAX_SPEED),
        _float(obj.get("vy", 0.0), "vy", MAX_SPEED),
    )
    return DeliveryMsg(
        id=_id(obj, key_id, n),
        k=_int(_field(obj, "k"), "k", 0, 1 << 62),
        t=_float(_field(obj, "t"), "t", 1e12),
        messages=tuple(messages),
        pose=pose,
        velocity=velocity,
    )


# --------------------------------------------------------------------------- the fast path
# Each decoder: the size, the compiled schema, then the checks that need the run's n. On
# any failure the reference decoder gives the verdict (and the reason).


def _key_and_id(payload_id: int | UnsetType, key_id: int, n: int) -> None:
    if not 0 <= key_id < n:
        raise Rejected("unknown_id", f"key names robot {key_id}, the run has {n}")
    if payload_id is not UNSET and payload_id != key_id:
        raise Rejected("id_mismatch", f"payload id {payload_id!r} on robot {key_id}'s key")


def decode_command(data: bytes, key_id: int, n: int) -> CommandMsg:
    """A velocity command that arrived on robot `key_id`'s key."""
    if len(data) > MAX_SMALL_BYTES:
        raise Rejected("oversize", f"{len(data)} bytes > {MAX_SMALL_BYTES}")
    try:
        w = _command_decoder.decode(data)
    except msgspec.DecodeError:
        return _reference_command(data, key_id, n)
    _key_and_id(w.id, key_id, n)
    return CommandMsg(key_id, w.k, w.vx, w.vy)


def decode_pose(data: bytes, key_id: int, n: int) -> PoseMsg:
    """A pose that arrived on robot `key_id`'s pose key."""
    if len(data) > MAX_SMALL_BYTES:
        raise Rejected("oversize", f"{len(data)} bytes > {MAX_SMALL_BYTES}")
    try:
        w = _pose_decoder.decode(data)
    except msgspec.DecodeError:
        return _reference_pose(data, key_id, n)
    _key_and_id(w.id, key_id, n)
    return PoseMsg(key_id, w.k, w.t, w.x, w.y, w.vx, w.vy)


def decode_delivery(data: bytes, key_id: int, n: int) -> DeliveryMsg:
    """A batch of deliveries to robot `key_id`; the inner payloads are checked later."""
    if len(data) > MAX_DELIVERY_BYTES:
        raise Rejected("oversize", f"{len(data)} bytes > {MAX_DELIVERY_BYTES}")
    try:
        w = _delivery_decoder.decode(data)
    except msgspec.DecodeError:
        return _reference_delivery(data, key_id, n)
    pose = None
    if w.x is not UNSET and w.y is not UNSET:
        pose = (w.x, w.y)
    elif w.x is not UNSET or w.y is not UNSET:
        return _reference_delivery(data, key_id, n)
    if any(sender >= n for sender, _ in w.m):
        return _reference_delivery(data, key_id, n)
    _key_and_id(w.id, key_id, n)
    return DeliveryMsg(key_id, w.k, w.t, tuple(w.m), pose, (w.vx, w.vy))


def decode_control(data: bytes) -> ControlMsg:
    """A control announcement."""
    obj = _unpack(data, MAX_SMALL_BYTES)
    command = _field(obj, "cmd")
    if command not in CONTROL_COMMANDS:
        raise Rejected("range", f"cmd {command!r}")
    reason = obj.get("reason", "")
    if type(reason) is not str:
        raise Rejected("type", "reason is not a string")
    speed = _float(obj.get("speed", 1.0), "speed", 1e6)
    if speed <= 0:
        raise Rejected("range", "speed <= 0")
    return ControlMsg(
        command=command,
        wall0=_float(obj.get("wall0", 0.0), "wall0", 1e12),
        speed=speed,
        reason=reason[:200],
    )


def decode_map(data: bytes, max_bytes: int = MAX_SETUP_BYTES) -> dict[str, Any]:
    """A free-form map (setup and snapshot replies): the envelope checks only."""
    obj = _unpack(data, max_bytes)
    del obj["v"]
    return obj


def number(obj: Mapping[str, Any], key: str, bound: float = 1e12) -> float:
    """A finite number field of a free-form map (Rejected if absent or bad)."""
    return _float(_field(obj, key), key, bound)


def integer(obj: Mapping[str, Any], key: str, lo: int = 0, hi: int = 1 << 62) -> int:
    """An int field of a free-form map (Rejected if absent or bad)."""
    return _int(_field(obj, key), key, lo, hi)


# --------------------------------------------------------------------------- broadcasts


class StateCodec:
    """Broadcasts of one law, whose shared variables `shared` declares: encode, decode.

    Decoding checks, in order: the size, msgpack, the version, every field's type, that
    floats are finite, the ranges (those up to n once n is known), and that a payload's
    id is its key's. The compiled schema takes what is good; anything it refuses goes to
    the reference decoder, which names the reason (or accepts it: its verdict stands).

    Args:
        shared: the law's broadcast variables, in their wire order.
    """

    def __init__(self, shared: SharedSchema) -> None:
        self.shared = shared
        wire = msgspec.defstruct(
            "StateWire",
            [
                ("v", Literal[1]),
                ("seq", _Seq),
                ("t", _Time),
                ("x", _Coord),
                ("y", _Coord),
                ("vx", _Speed),
                ("vy", _Speed),
                ("s", shared.wire_type()),
                ("id", int | UnsetType, UNSET),
                ("late", _Time, 0.0),
                ("rej", dict[_Reason, _Seq] | None, None),
                ("fs", bool, False),
            ],
            frozen=True,
            omit_defaults=True,
            forbid_unknown_fields=True,
        )
        self._wire: Any = wire  # made here: what mypy knows of it is a Struct's fields
        self.decoder: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(wire)
        self._fits = shared.fits()
        self._encoder = msgspec.msgpack.Encoder(enc_hook=_plain_number)

    def encode(self, msg: StateMsg) -> bytes:
        """The wire form of a broadcast."""
        return self._encoder.encode(
            self._wire(
                SCHEMA, msg.seq, msg.t, msg.x, msg.y, msg.vx, msg.vy, msg.shared,
                id=msg.id, late=msg.late, rej=dict(msg.rejected) if msg.rejected else None,
                fs=msg.failsafe,
            )
        )  # fmt: skip

    def decode(self, data: bytes, key_id: int, n: int) -> StateMsg:
        """A broadcast that arrived on robot `key_id`'s key in a run of `n` robots."""
        if len(data) > MAX_STATE_BYTES:
            raise Rejected("oversize", f"{len(data)} bytes > {MAX_STATE_BYTES}")
        try:
            w = self.decoder.decode(data)
        except msgspec.DecodeError:
            return self.reference(data, key_id, n)
        if not self._fits(w.s, n):
            return self.reference(data, key_id, n)
        _key_and_id(w.id, key_id, n)
        return StateMsg(key_id, w.seq, w.t, w.x, w.y, w.vx, w.vy, w.s, w.late, w.rej, w.fs)

    def reference(self, data: bytes, key_id: int, n: int) -> StateMsg:
        """`decode` by msgpack and Python checks: the reasons, in their order."""
        obj = _unpack(data, MAX_STATE_BYTES)
        return StateMsg(
            id=_id(obj, key_id, n),
            seq=_int(_field(obj, "seq"), "seq", 0, 1 << 62),
            t=_float(_field(obj, "t"), "t", 1e12),
            x=_float(_field(obj, "x"), "x", MAX_COORD),
            y=_float(_field(obj, "y"), "y", MAX_COORD),
            vx=_float(_field(obj, "vx"), "vx", MAX_SPEED),
            vy=_float(_field(obj, "vy"), "vy", MAX_SPEED),
            shared=self.reference_shared(_field(obj, "s"), n),
            late=_float(obj.get("late", 0.0), "late", 1e12),
            rejected=_rejections(obj.get("rej")),
            failsafe=_bool(obj.get("fs", False), "fs"),
        )

    def reference_shared(self, value: Any, n: int) -> tuple[Any, ...]:
        """The shared variables of a broadcast, checked against a run of n robots."""
        fields = self.shared.fields
        if type(value) is not list or len(value) != len(fields):
            raise Rejected("type", f"shared is not a list of {len(fields)}")
        out = []
        for (name, kind), v in zip(fields, value, strict=True):
            if not isinstance(kind, OptionalTuple):
                out.append(_scalar(v, name, kind, n))
                continue
            if v is None:
                out.append(None)
                continue
            names = [sub for sub, _ in kind.fields]
            if type(v) is not list or len(v) != len(names):
                raise Rejected("type", f"{name} is not [{', '.join(names)}]")
            out.append(
                tuple(
                    _scalar(x, f"{name}.{sub}", k, n)
                    for (sub, k), x in zip(kind.fields, v, strict=True)
                )
            )
        return tuple(out)


def _plain_number(value: Any) -> Any:
    """A numpy scalar (a compiled engine's) as the Python number msgpack writes."""
    item = getattr(value, "item", None)
    if item is None:
        raise NotImplementedError(f"cannot encode {type(value).__name__}")
    return item()


def _scalar(value: Any, name: str, kind: Scalar, n: int) -> Any:
    if isinstance(kind, Bool):
        return _bool(value, name)
    if isinstance(kind, Float):
        return _float(value, name, kind.bound)
    return _int(value, name, kind.lo, kind.hi if kind.n_plus is None else n + kind.n_plus)
