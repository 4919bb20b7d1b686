"""The frames the view server sends the page: compact binary, with deltas.

One frame is one WebSocket binary message:

    u32 little-endian  length H of the header
    H bytes            the header, UTF-8 JSON, padded with spaces to a multiple of 4
    arrays             each field's bytes, little-endian, each padded to a multiple of 4

The header names the frame's time and counters and lists its fields as
``[name, dtype, count]`` (dtype ``f4``, ``u1``, ``u2`` or ``u4``), in the order their
bytes follow. Positions and per-robot flags go in every frame; the coordination
variables (stage, N, ξ, K, ψ, φ, calm/anchor/descending) only when they changed since
the last frame sent on that connection (`DeltaEncoder`): in stage two they rarely do, so
a frame of 1000 robots is mostly its 8 kB of positions.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Bits of a robot's status flags.
STATUS_DOWN = 1  # killed (its process is gone), or its token was lost
STATUS_PAUSED = 2  # stopped by the nemesis (SIGSTOP)
STATUS_PARTITIONED = 4  # cut off from the rest by a partition
STATUS_FAILSAFE = 8  # holding still: it lost its pose

# Bits of the coordination flags.
FLAG_CALM = 1
FLAG_ANCHOR = 2
FLAG_DESCENDING = 4

VARIABLE_DTYPES: Mapping[str, str] = {
    "stage": "u1",
    "N": "u2",
    "xi": "u2",
    "K": "u2",
    "psi": "f4",
    "phi": "f4",
    "flags": "u1",
}
_NUMPY_DTYPES = {"f4": "<f4", "u1": "u1", "u2": "<u2", "u4": "<u4"}
_ALIGN_BYTES = 4  # Float32Array and Uint32Array views need 4-byte offsets
# Above this many robots a lattice fit takes long (0.4 s at 300, 4 s at 1000): the page
# asks for one only while paused, and a live run shows none.
LATTICE_EVERY_FRAME_MAX_N = 100


@dataclass(frozen=True)
class Frame:
    """What the page draws at one instant of a run.

    Attributes:
        t: simulated time, s.
        k: the step (or period) number of the positions.
        x: every robot's x, m (index = robot id).
        y: every robot's y, m.
        variables: the coordination variables by name (`VARIABLE_DTYPES`), or empty
            before any robot reported them.
        status: `STATUS_*` bits per robot.
        lost_links: sender, receiver pairs of deliveries lost lately, flattened.
        lattice: the fitted lattice's sites, x0, y0, x1, y1, ... (index = robot id), or
            None when not asked for or not known.
        counters: the numbers shown beside the picture (messages, stages, error, ...).
    """

    t: float
    k: int
    x: np.ndarray
    y: np.ndarray
    variables: Mapping[str, np.ndarray] = field(default_factory=dict)
    status: np.ndarray | None = None
    lost_links: np.ndarray | None = None
    lattice: np.ndarray | None = None
    counters: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Robots in the frame."""
        return len(self.x)


def stage_counts(stage: np.ndarray | None, n: int) -> dict[str, int]:
    """Robots in stage one and in stage two (all in stage one before any report)."""
    if stage is None:
        return {"stage1": n, "stage2": 0}
    two = int(np.count_nonzero(stage == 2))
    return {"stage1": len(stage) - two, "stage2": two}


class DeltaEncoder:
    """Encodes the frames of one connection, leaving out variables it already sent."""

    def __init__(self) -> None:
        self._sent: dict[str, bytes] = {}

    def encode(self, frame: Frame, extra: Mapping[str, Any] | None = None) -> bytes:
        """The binary message of `frame`; `extra` goes into its header as it is."""
        arrays: list[tuple[str, str, bytes, int]] = [
            _array("x", "f4", frame.x),
            _array("y", "f4", frame.y),
        ]
        for name, values in frame.variables.items():
            entry = _array(name, VARIABLE_DTYPES[name], values)
            if self._sent.get(name) != entry[2]:
                self._sent[name] = entry[2]
                arrays.append(entry)
        if frame.status is not None:
            arrays.append(_array("status", "u1", frame.status))
        if frame.lost_links is not None:
            arrays.append(_array("lost", "u4", frame.lost_links))
        if frame.lattice is not None:
            arrays.append(_array("lattice", "f4", frame.lattice))
        header = {
            "type": "frame",
            "t": frame.t,
            "k": frame.k,
            "n": frame.n,
            "counters": dict(frame.counters),
            "fields": [[name, dtype, count] for name, dtype, _, count in arrays],
            **(extra or {}),
        }
        return pack(header, [data for _, _, data, _ in arrays])


def _array(name: str, dtype: str, values: np.ndarray) -> tuple[str, str, bytes, int]:
    data = np.ascontiguousarray(values, dtype=_NUMPY_DTYPES[dtype]).tobytes()
    return name, dtype, data, len(values)


def pack(header: Mapping[str, Any], arrays: list[bytes]) -> bytes:
    """Header and arrays as one message, every part aligned to 4 bytes."""
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    text += b" " * (-len(text) % _ALIGN_BYTES)
    parts = [struct.pack("<I", len(text)), text]
    for data in arrays:
        parts.append(data)
        parts.append(b"\0" * (-len(data) % _ALIGN_BYTES))
    return b"".join(parts)


def unpack(message: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Header and arrays of a message made by `pack` (the page's decoder, in Python)."""
    (length,) = struct.unpack_from("<I", message)
    header = json.loads(message[4 : 4 + length])
    offset = 4 + length
    arrays: dict[str, np.ndarray] = {}
    for name, dtype, count in header["fields"]:
        dt = np.dtype(_NUMPY_DTYPES[dtype])
        arrays[name] = np.frombuffer(message, dt, count, offset)
        size = dt.itemsize * count
        offset += size + (-size % _ALIGN_BYTES)
    return header, arrays


def finite_or_none(value: Any) -> float | None:
    """A float that JSON can carry, or None (NaN, infinity, missing)."""
    if isinstance(value, int | float) and np.isfinite(value):
        return float(value)
    return None


def lattice_sites(
    x: np.ndarray, y: np.ndarray, K: np.ndarray | None, s1: float | None, s2: float | None
) -> np.ndarray | None:
    """The sites of the lattice fitted to the robots (row length: the most common K).

    Returns x0, y0, x1, y1, ... as float32 (index = robot id), or None without spacings.
    """
    if not s1 or not s2 or len(x) == 0:
        return None
    from zenform.world.formation import fit_lattice  # scipy: a second to load, only needed here

    if K is not None and len(K) == len(x):
        values, counts = np.unique(np.asarray(K, dtype=np.int64), return_counts=True)
        row = int(values[np.argmax(counts)])
    else:
        row = 1
    fit = fit_lattice(np.stack([x, y], axis=1), s1, s2, min(max(row, 1), len(x)))
    return fit.sites.ravel().astype(np.float32)
