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

The periodic kinds (pose and agents, deliveries and timing) grow with n x duration: a
`LogPolicy` given to the `LogWriter` says which periods' records of them the log keeps
(`LogPolicy.within` picks one that keeps a run within a byte budget). A decimated log
says so in its `run` record (`"log": {"state_every": .., "decisions_every": ..}`); a full
log's records are what they always were.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import msgpack
import numpy as np

from zenform.agents.lawapi import Law
from zenform.agents.state import Broadcast

SCHEMA = 1
LOG_NAME = "log.msgpack"
DELIVERED = 0  # outcome codes of a delivery decision: delivered,
LOST = 1  # never delivered,
DUPLICATE = 2  # or delivered once more (an extra copy, with its own delay)


STATE_KINDS = frozenset({"pose", "agents"})  # decimated by LogPolicy.state_every
DECISION_KINDS = frozenset({"deliveries", "timing"})  # by LogPolicy.decisions_every

# Estimates of the msgpack bytes of the records, for LogPolicy.within.
FLOAT_BYTES = 9
BOOL_BYTES = 1
TIMING_KEYS_BYTES = 56  # a `timing` record's map header, keys and its kind's name
RECORD_OVERHEAD_BYTES = 100  # kind, k, t and list headers of one record


def int_bytes(largest: int) -> int:
    """The msgpack bytes of a non-negative int up to `largest`."""
    if largest < 128:
        return 1
    return 3 if largest < 2**16 else 5


@dataclass(frozen=True)
class LogPolicy:
    """Which records of the periodic kinds a run log keeps.

    A record of step (or period) k is kept iff k is a multiple of its stream's factor:
    `state_every` for `pose` and `agents`, `decisions_every` for `deliveries` and
    `timing` (whose k is the robot's own sample number). Every other kind is always kept.

    Attributes:
        state_every: steps between kept `pose`/`agents` records (>= 1; 1 = every step).
        decisions_every: steps between kept `deliveries`/`timing` records (>= 1).
    """

    state_every: int = 1
    decisions_every: int = 1

    def __post_init__(self) -> None:
        if self.state_every < 1 or self.decisions_every < 1:
            raise ValueError(f"LogPolicy factors must be >= 1, got {self}")

    @property
    def full(self) -> bool:
        """Whether every record is kept."""
        return self.state_every == 1 and self.decisions_every == 1

    def keeps_state(self, k: int) -> bool:
        """Whether the `pose` and `agents` records of step k are kept."""
        return k % self.state_every == 0

    def keeps_decisions(self, k: int) -> bool:
        """Whether the `deliveries` record of step k (a `timing` record of sample k) is kept."""
        return k % self.decisions_every == 0

    def keeps(self, record: dict[str, Any]) -> bool:
        """Whether a record is kept (a periodic kind without an int k is kept)."""
        kind, k = record.get("kind"), record.get("k")
        if not isinstance(k, int):
            return True
        if kind in STATE_KINDS:
            return self.keeps_state(k)
        if kind in DECISION_KINDS:
            return self.keeps_decisions(k)
        return True

    def as_record(self) -> dict[str, int]:
        """The policy as the run record's `log` entry."""
        return {"state_every": self.state_every, "decisions_every": self.decisions_every}

    @staticmethod
    def within(budget_bytes: float, estimate: LogEstimate) -> LogPolicy:
        """The least decimation whose log fits `budget_bytes`, by `estimate`.

        The full log is kept if its estimate fits. Otherwise each stream (states;
        decisions) gets half the budget, or all that the other leaves if that one fits
        in its half, and keeps every m-th period with m as small as fits.
        """
        state, decisions = estimate.state_bytes, estimate.decision_bytes
        if state + decisions <= budget_bytes:
            return LogPolicy()
        half = budget_bytes / 2.0
        state_share = max(half, budget_bytes - decisions)
        decision_share = max(half, budget_bytes - state)
        return LogPolicy(
            state_every=max(1, math.ceil(state / state_share)),
            decisions_every=max(1, math.ceil(decisions / decision_share)),
        )


@dataclass(frozen=True)
class LogEstimate:
    """The estimated bytes of a full log, by stream.

    Attributes:
        state_bytes: the `pose` and `agents` records.
        decision_bytes: the `deliveries` (and `timing`) records.
    """

    state_bytes: float
    decision_bytes: float

    @staticmethod
    def of(n: int, steps: int, links_per_robot: float, timing: bool) -> LogEstimate:
        """The full log of a run, from the msgpack sizes of its records' fields.

        Args:
            n: robots.
            steps: steps (periods T) of the run.
            links_per_robot: receivers of one broadcast, on average over the run.
            timing: async timing: every sample adds a `timing` record and the
                deliveries carry seq and delay.
        """
        robot, step = int_bytes(n), int_bytes(steps)
        link = 2 * robot + 1 + ((step + FLOAT_BYTES) if timing else 0)  # + seq, delay
        per_step_decisions = n * links_per_robot * link + RECORD_OVERHEAD_BYTES
        if timing:
            per_step_decisions += n * (TIMING_KEYS_BYTES + robot + step + 4 * FLOAT_BYTES)
        per_robot_state = 4 * FLOAT_BYTES + 3 * robot + 2 * int_bytes(2) + 3 * BOOL_BYTES
        return LogEstimate(
            state_bytes=steps * (n * per_robot_state + 2 * RECORD_OVERHEAD_BYTES),
            decision_bytes=steps * per_step_decisions,
        )

    def decimated(self, policy: LogPolicy) -> float:
        """Estimated bytes of the log `policy` keeps."""
        return self.state_bytes / policy.state_every + self.decision_bytes / policy.decisions_every


FULL_LOG = LogPolicy()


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


def law_agents_record(k: int, t: float, law: Law, shared: list[Any]) -> dict[str, Any]:
    """The `agents` record of step k for any law: each field of its schema, every robot's."""
    columns = zip(*(law.to_wire(b) for b in shared), strict=True)
    record: dict[str, Any] = {"kind": "agents", "k": k, "t": t}
    for name, column in zip(law.schema.names, columns, strict=True):
        record[name] = [list(v) if isinstance(v, tuple) else v for v in column]
    return record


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

    Every record goes through `write`, which drops the periodic records the policy
    does not keep: an engine that writes through it is decimated like any other.

    Args:
        path: the log file; created, or appended to.
        policy: which periodic records to keep (default: all).
    """

    def __init__(self, path: str | os.PathLike[str], policy: LogPolicy = FULL_LOG) -> None:
        self.path = Path(path)
        self.policy = policy
        self._file: BinaryIO = open(self.path, "ab")
        self._packer = msgpack.Packer(use_bin_type=True)

    def write(self, record: dict[str, Any], always: bool = False) -> None:
        """Append one record (buffered until `flush`), unless the policy drops it.

        Args:
            record: the record.
            always: keep it whatever the policy (the final pose of a run).
        """
        if always or self.policy.keeps(record):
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


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector (the previous state is restored on exit).

    Reading a large log creates tens of millions of objects, none in a cycle: each
    collection the allocations trigger would walk every list already read (4x the time
    of a 160 MB log).
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def read_log(path: str | os.PathLike[str]) -> LogContents:
    """Read every complete record of a log; a torn or corrupt tail is skipped.

    The file is streamed through the unpacker, so a log of any size reads in bounded
    buffer memory (the records themselves are kept).
    """
    records: list[dict[str, Any]] = []
    good = 0
    with open(path, "rb") as f, gc_paused():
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
