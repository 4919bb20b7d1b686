"""The run log: msgpack records appended while a run goes, readable after a kill.

Each record is one msgpack map with a "kind". The writer flushes after every step, so
what reached the OS survives a crash of the process; a reader skips a torn last record
and keeps everything before it.

Kinds written by the simulator (schema 1):
  run         n, mode, seed, params, schema: once, first
  pose        k, t, x[], y[]: ground truth of every robot at step k
  agents      k, t, K[], psi[], phi[], xi[], N[], stage[], anchor[], descending[],
              calm[]: each robot's coordination variables at step k (index = robot id)
  deliveries  k, t, sender[], receiver[], outcome[]: every delivery decision of the
              broadcast round of step k (outcome 0 = delivered, 1 = lost, 2 = an
              extra copy delivered); async runs add seq[] and delay[] (s) and gather
              the decisions of one period T

Kinds added by the world broker of `zenform launch`:
  timing      t, agent, k, interval, lateness: one step of an async agent's loop
  rejected    t, reasons{}: messages dropped as malformed so far (cumulative)
  failsafe    t, agent, reason: a robot stopped moving because it lost its pose
  lost        t, agent: a robot's liveliness token vanished
  metric      t, error, K, formed: the formation error of Definition 2.1
  nemesis     t, agent, event, phase: a kill/pause of the nemesis schedule ("down") or
              its end ("up")
  end         steps, final_time, reason
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import msgpack
import numpy as np

from agents.state import Broadcast

SCHEMA = 1
LOG_NAME = "log.msgpack"
DELIVERED = 0  # outcome codes of a delivery decision: delivered,
LOST = 1  # never delivered,
DUPLICATE = 2  # or delivered once more (an extra copy, with its own delay)


def pose_record(k: int, t: float, positions: np.ndarray) -> dict[str, Any]:
    """The `pose` record of step k: ground truth of every robot."""
    return {
        "kind": "pose",
        "k": k,
        "t": t,
        "x": positions[:, 0].tolist(),
        "y": positions[:, 1].tolist(),
    }


def agents_record(k: int, t: float, shared: list[Broadcast]) -> dict[str, Any]:
    """The `agents` record of step k: every robot's coordination variables."""
    return {
        "kind": "agents",
        "k": k,
        "t": t,
        "K": [b.K for b in shared],
        "psi": [b.psi for b in shared],
        "phi": [b.phi for b in shared],
        "xi": [b.xi for b in shared],
        "N": [b.N for b in shared],
        "stage": [b.stage for b in shared],
        "anchor": [b.anchor for b in shared],
        "descending": [b.descending for b in shared],
        "calm": [b.calm for b in shared],
    }


def deliveries_record(
    k: int, t: float, senders: np.ndarray, receivers: np.ndarray, outcome: list[int]
) -> dict[str, Any]:
    """The `deliveries` record of step k's broadcast round: one decision per link."""
    return {
        "kind": "deliveries",
        "k": k,
        "t": t,
        "sender": senders.tolist(),
        "receiver": receivers.tolist(),
        "outcome": outcome,
    }


class LogWriter:
    """Appends records to a run log; use as a context manager.

    Args:
        path: the log file; created, or appended to.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._file: BinaryIO = open(self.path, "ab")
        self._packer = msgpack.Packer(use_bin_type=True)

    def write(self, record: dict[str, Any]) -> None:
        """Append one record (buffered until `flush`)."""
        self._file.write(self._packer.pack(record))

    def flush(self) -> None:
        """Hand what was written to the OS, so a killed process loses none of it."""
        self._file.flush()

    def close(self) -> None:
        """Flush and close the file."""
        if not self._file.closed:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@dataclass(frozen=True)
class LogContents:
    """A log as read back.

    Attributes:
        records: every complete record, in order.
        bytes_read: bytes of the file the complete records span.
        bytes_total: size of the file.
    """

    records: list[dict[str, Any]]
    bytes_read: int
    bytes_total: int

    @property
    def complete(self) -> bool:
        """Whether the file ended on a record boundary (nothing torn was skipped)."""
        return self.bytes_read == self.bytes_total

    def of_kind(self, kind: str) -> Iterator[dict[str, Any]]:
        """The records of one kind, in order."""
        return (r for r in self.records if r.get("kind") == kind)


def read_log(path: str | os.PathLike[str]) -> LogContents:
    """Read every complete record of a log; a torn or corrupt tail is skipped.

    The file is streamed through the unpacker, so a log of any size reads in bounded
    buffer memory (the records themselves are kept).
    """
    records: list[dict[str, Any]] = []
    good = 0
    with open(path, "rb") as f:
        total = os.fstat(f.fileno()).st_size
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False)
        try:
            for record in unpacker:
                if not isinstance(record, dict):
                    break
                records.append(record)
                good = unpacker.tell()
        except (msgpack.UnpackException, ValueError):
            pass
    return LogContents(records, good, total)
