"""Replay: a run log read as it grows, and the frame of any instant of it.

The log is indexed once, record by record, keeping only where each per-step record lies
in the file (and small things: metrics, nemesis, counts); a frame decodes the few records
it needs from the file again, through a small cache. Memory stays bounded by the index,
whatever the log's size, and a log still being written is followed by `RunLog.poll`.
Records are found by their own time `t`, never by assuming every step is present: a
decimated log replays the same way, only coarser.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np

from zenform.experiments.view.frames import (
    FLAG_ANCHOR,
    FLAG_CALM,
    FLAG_DESCENDING,
    STATUS_DOWN,
    STATUS_FAILSAFE,
    STATUS_PARTITIONED,
    STATUS_PAUSED,
    Frame,
    finite_or_none,
    lattice_sites,
    stage_counts,
)
from zenform.experiments.view.runinfo import Outage
from zenform.world.runlog import LOST

LOSS_WINDOW_S = 0.5  # simulated s of lost deliveries drawn at each instant
RATE_WINDOW_S = 1.0  # simulated s over which messages/s is counted
FAILSAFE_HOLD_S = 0.5  # a robot shows as failsafe this long after its last failsafe record
CACHED_RECORDS = 512  # decoded per-step records kept
HEARD_LOOKBACK = 50  # deliveries records searched back for what a robot last heard
READ_CHUNK_BYTES = 1 << 20


@dataclass
class _Index:
    """Where the records of one per-step kind lie in the file, in the order written."""

    t: list[float] = field(default_factory=list)
    k: list[int] = field(default_factory=list)
    start: list[int] = field(default_factory=list)
    end: list[int] = field(default_factory=list)

    def add(self, record: dict[str, Any], start: int, end: int) -> None:
        self.t.append(float(record.get("t", 0.0)))
        self.k.append(int(record.get("k", len(self.k))))
        self.start.append(start)
        self.end.append(end)

    def at(self, t: float) -> int | None:
        """The last record at or before t, or None if none is."""
        i = bisect.bisect_right(self.t, t) - 1
        return i if i >= 0 else None


@dataclass(frozen=True)
class Event:
    """A change of a robot's state: ``down``, ``up``, ``pause`` or ``resume``."""

    t: float
    robot: int
    change: str


class RunLog:
    """A run log, indexed as far as it is written.

    Args:
        path: the log file (it must exist).

    Attributes:
        head: the `run` record, once read.
        end: the `end` record, once read.
        corrupt: where and why reading stopped on bytes that are no msgpack record.
        version: grows whenever `poll` read something new.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: BinaryIO = open(path, "rb")
        self._reader: BinaryIO = open(path, "rb")
        self._unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
        self._consumed = 0  # bytes of the whole records read so far
        self._fed = 0
        self.head: dict[str, Any] | None = None
        self.end: dict[str, Any] | None = None
        self.corrupt: str | None = None
        self.version = 0
        self.poses = _Index()
        self.agents = _Index()
        self.deliveries = _Index()
        self._delivered: list[int] = []  # cumulative, per deliveries record
        self._lost: list[int] = []
        self.metrics: list[dict[str, Any]] = []
        self.events: list[Event] = []
        self._failsafe: dict[int, list[float]] = collections.defaultdict(list)
        self._rejected_t: list[float] = []
        self._rejected_total: list[int] = []
        self._decode = functools.lru_cache(maxsize=CACHED_RECORDS)(self._decode_uncached)
        self._fits: dict[int, np.ndarray | None] = {}

    def close(self) -> None:
        """Close the file handles."""
        self._file.close()
        self._reader.close()

    # ------------------------------------------------------------------ reading

    @property
    def bytes_read(self) -> int:
        """Bytes of the file that whole records span."""
        return self._consumed

    @property
    def bytes_pending(self) -> int:
        """Bytes read from the file that are not (yet) a whole record."""
        return self._fed - self._consumed

    def poll(self) -> bool:
        """Read what was appended since the last call; True if any record was."""
        if self.corrupt is not None:
            return False
        new = 0
        while chunk := self._file.read(READ_CHUNK_BYTES):
            self._fed += len(chunk)
            self._unpacker.feed(chunk)
            try:
                for record in self._unpacker:
                    start, self._consumed = self._consumed, self._unpacker.tell()
                    if not isinstance(record, dict):
                        self.corrupt = f"byte {start}: a record that is not a map"
                        break
                    self._take(record, start, self._consumed)
                    new += 1
            except (msgpack.UnpackException, ValueError) as exc:
                self.corrupt = f"byte {self._consumed}: not a msgpack record ({exc})"
            if self.corrupt is not None:
                break
        if new:
            self.version += 1
        return new > 0

    def _take(self, record: dict[str, Any], start: int, end: int) -> None:
        kind = record.get("kind")
        if kind == "pose":
            self.poses.add(record, start, end)
        elif kind == "agents":
            self.agents.add(record, start, end)
        elif kind == "deliveries":
            self.deliveries.add(record, start, end)
            outcome = np.asarray(record.get("outcome", ()), dtype=np.int64)
            lost = int(np.count_nonzero(outcome == LOST))
            self._delivered.append(self._last(self._delivered) + len(outcome) - lost)
            self._lost.append(self._last(self._lost) + lost)
        elif kind == "metric":
            self.metrics.append({
                "t": float(record.get("t", 0.0)),
                "error": finite_or_none(record.get("error")),
                "K": record.get("K"),
                "formed": bool(record.get("formed")),
            })  # fmt: skip
        elif kind == "nemesis":
            self._take_nemesis(record)
        elif kind == "lost":
            self.events.append(Event(float(record["t"]), int(record["agent"]), "down"))
        elif kind == "failsafe":
            self._failsafe[int(record["agent"])].append(float(record["t"]))
        elif kind == "rejected":
            self._rejected_t.append(float(record.get("t", 0.0)))
            reasons = record.get("reasons") or {}
            self._rejected_total.append(sum(int(v) for v in reasons.values()))
        elif kind == "run":
            self.head = record
        elif kind == "end":
            self.end = record

    def _take_nemesis(self, record: dict[str, Any]) -> None:
        up = record.get("phase") == "up"
        if record.get("event") == "pause":
            change = "resume" if up else "pause"
        else:
            change = "up" if up else "down"
        self.events.append(Event(float(record["t"]), int(record["agent"]), change))

    @staticmethod
    def _last(values: list[int]) -> int:
        return values[-1] if values else 0

    def _decode_uncached(self, start: int, end: int) -> dict[str, Any]:
        self._reader.seek(start)
        return msgpack.unpackb(self._reader.read(end - start), raw=False, strict_map_key=False)

    # ------------------------------------------------------------------ what it says

    @property
    def t_range(self) -> tuple[float, float]:
        """The first and last time with positions, s."""
        if not self.poses.t:
            return 0.0, 0.0
        return self.poses.t[0], self.poses.t[-1]

    def state(self) -> str:
        """``complete``, ``torn``, ``corrupt`` or ``growing`` (no end record yet)."""
        if self.corrupt is not None:
            return "corrupt"
        if self.end is not None:
            return "complete" if self.bytes_pending == 0 else "torn"
        return "growing"

    def timeline(self, torn_tail: bool) -> dict[str, Any]:
        """The page's view of the whole log: its span, metric series, events, state.

        Args:
            torn_tail: the writer is gone (summary written) yet bytes are left over.
        """
        t0, t1 = self.t_range
        state = self.state()
        if state == "growing" and torn_tail:
            state = "torn"
        return {
            "type": "timeline",
            "t0": t0,
            "t1": t1,
            "steps": len(self.poses.t),
            "state": state,
            "corrupt": self.corrupt,
            "bytes_read": self.bytes_read,
            "bytes_pending": self.bytes_pending,
            "end": self.end,
            "metrics": [[m["t"], m["error"], m["formed"]] for m in self.metrics],
            "events": [[e.t, e.robot, e.change] for e in self.events],
        }

    def frame(
        self, t: float, schedule: tuple[Outage, ...], extra_events: list[Event]
    ) -> Frame | None:
        """The frame at simulated time t (the last positions at or before it), or None."""
        i = self.poses.at(t)
        if i is None:
            if not self.poses.t:
                return None
            i = 0
        pose = self._decode(self.poses.start[i], self.poses.end[i])
        x = np.asarray(pose["x"], dtype=np.float64)
        y = np.asarray(pose["y"], dtype=np.float64)
        n = len(x)
        now = self.poses.t[i]
        variables = self._variables(now)
        status = self.status(now, n, schedule, extra_events)
        counters = {
            **stage_counts(variables.get("stage"), n),
            **self._message_counts(now),
            **self._metric_at(now),
            "down": int(np.count_nonzero(status & STATUS_DOWN)),
        }
        return Frame(
            t=now,
            k=self.poses.k[i],
            x=x,
            y=y,
            variables=variables,
            status=status,
            lost_links=self._lost_links(now),
            counters=counters,
        )

    def _variables(self, t: float) -> dict[str, np.ndarray]:
        j = self.agents.at(t)
        if j is None:
            return {}
        rec = self._decode(self.agents.start[j], self.agents.end[j])
        if "stage" not in rec:  # another law's variables: the page draws the rectangle's
            return {}
        flags = (
            np.asarray(rec.get("calm", ()), dtype=np.uint8) * FLAG_CALM
            + np.asarray(rec.get("anchor", ()), dtype=np.uint8) * FLAG_ANCHOR
            + np.asarray(rec.get("descending", ()), dtype=np.uint8) * FLAG_DESCENDING
        )
        out = {name: np.asarray(rec[name]) for name in ("stage", "N", "xi", "K", "psi", "phi")}
        out["flags"] = flags.astype(np.uint8)
        return out

    def status(
        self, t: float, n: int, schedule: tuple[Outage, ...], extra_events: list[Event]
    ) -> np.ndarray:
        """Every robot's `STATUS_*` bits at time t."""
        status = np.zeros(n, dtype=np.uint8)
        for event in sorted([*self.events, *extra_events], key=lambda e: e.t):
            if event.t > t or not 0 <= event.robot < n:
                continue
            if event.change == "down":
                status[event.robot] |= STATUS_DOWN
            elif event.change == "up":
                status[event.robot] &= ~np.uint8(STATUS_DOWN)
            elif event.change == "pause":
                status[event.robot] |= STATUS_PAUSED
            else:
                status[event.robot] &= ~np.uint8(STATUS_PAUSED)
        for outage in schedule:
            if outage.kind == "partition" and outage.at <= t < (outage.until or np.inf):
                for robot in outage.robots:
                    if 0 <= robot < n:
                        status[robot] |= STATUS_PARTITIONED
        for robot, times in self._failsafe.items():
            j = bisect.bisect_right(times, t) - 1
            if 0 <= robot < n and j >= 0 and t - times[j] <= FAILSAFE_HOLD_S:
                status[robot] |= STATUS_FAILSAFE
        return status

    def _message_counts(self, t: float) -> dict[str, Any]:
        d = self.deliveries
        j = d.at(t)
        delivered = self._delivered[j] if j is not None else 0
        lost = self._lost[j] if j is not None else 0
        before = d.at(t - RATE_WINDOW_S)
        window = min(RATE_WINDOW_S, t - d.t[0]) if d.t else 0.0
        rate = lost_rate = None
        if j is not None and window > 0:
            rate = (delivered - (self._delivered[before] if before is not None else 0)) / window
            lost_rate = (lost - (self._lost[before] if before is not None else 0)) / window
        rejected = self._rejected_at(t)
        return {
            "delivered": delivered,
            "dropped": lost,
            "rejected": rejected,
            "delivered_per_s": rate,
            "dropped_per_s": lost_rate,
            "rejected_per_s": (rejected - self._rejected_at(t - window)) / window
            if window > 0
            else None,
        }

    def _rejected_at(self, t: float) -> int:
        """Messages rejected up to time t (the records are cumulative)."""
        r = bisect.bisect_right(self._rejected_t, t) - 1
        return self._rejected_total[r] if r >= 0 else 0

    def _metric_at(self, t: float) -> dict[str, Any]:
        times = [m["t"] for m in self.metrics]  # a few per simulated second: cheap
        j = bisect.bisect_right(times, t) - 1
        if j < 0:
            return {"error": None, "formed": False, "K": None}
        m = self.metrics[j]
        return {"error": m["error"], "formed": m["formed"], "K": m["K"]}

    def _lost_links(self, t: float) -> np.ndarray:
        d = self.deliveries
        hi = d.at(t)
        if hi is None:
            return np.zeros(0, dtype=np.uint32)
        lo = bisect.bisect_right(d.t, t - LOSS_WINDOW_S)
        pairs = []
        for j in range(lo, hi + 1):
            rec = self._decode(d.start[j], d.end[j])
            outcome = np.asarray(rec.get("outcome", ()), dtype=np.int64)
            lost = outcome == LOST
            if lost.any():
                sender = np.asarray(rec["sender"], dtype=np.uint32)[lost]
                receiver = np.asarray(rec["receiver"], dtype=np.uint32)[lost]
                pairs.append(np.stack([sender, receiver], axis=1).ravel())
        if not pairs:
            return np.zeros(0, dtype=np.uint32)
        return np.unique(np.concatenate(pairs).reshape(-1, 2), axis=0).ravel()

    async def with_lattice(self, frame: Frame) -> Frame:
        """`frame` with the sites of the lattice fitted to it (cached per pose record).

        The fit runs in a thread (seconds at n = 1000), so the server keeps serving.
        """
        i = self.poses.at(frame.t)
        if i is None:
            return frame
        if i not in self._fits:
            params = (self.head or {}).get("params", {})
            K = frame.variables.get("K")
            self._fits[i] = await asyncio.to_thread(
                lattice_sites, frame.x, frame.y, K, params.get("s1"), params.get("s2")
            )
        return dataclasses.replace(frame, lattice=self._fits[i])

    def robot(self, t: float, robot: int) -> dict[str, Any] | None:
        """Robot `robot`'s variables at time t and whom it last heard, or None."""
        i = self.poses.at(t)
        if i is None or robot < 0:
            return None
        pose = self._decode(self.poses.start[i], self.poses.end[i])
        if robot >= len(pose["x"]):
            return None
        out: dict[str, Any] = {
            "type": "robot",
            "id": robot,
            "t": self.poses.t[i],
            "x": pose["x"][robot],
            "y": pose["y"][robot],
        }
        j = self.agents.at(t)
        if j is not None:
            rec = self._decode(self.agents.start[j], self.agents.end[j])
            for name in ("K", "psi", "phi", "xi", "N", "stage", "calm", "anchor", "descending"):
                if name in rec:
                    out[name] = rec[name][robot]
        out.update(self._heard(t, robot))
        return out

    def _heard(self, t: float, robot: int) -> dict[str, Any]:
        """The senders of the last deliveries decided for `robot` at or before t."""
        d = self.deliveries
        hi = d.at(t)
        for j in range(hi if hi is not None else -1, max(-1, (hi or 0) - HEARD_LOOKBACK), -1):
            rec = self._decode(d.start[j], d.end[j])
            receiver = np.asarray(rec.get("receiver", ()), dtype=np.int64)
            mine = receiver == robot
            if not mine.any():
                continue
            sender = np.asarray(rec["sender"], dtype=np.int64)[mine]
            outcome = np.asarray(rec["outcome"], dtype=np.int64)[mine]
            return {
                "heard_t": d.t[j],
                "heard": sorted(set(sender[outcome != LOST].tolist())),
                "missed": sorted(set(sender[outcome == LOST].tolist())),
            }
        return {"heard_t": None, "heard": [], "missed": []}
