"""How well the robots of an async run kept time, from its run directory.

Two views, from two logs:

* lateness: how late each control step started against the robot's own schedule,
  from the world's `timing` records (each broadcast carries its step's lateness; the
  log's policy may keep every m-th), in units of T;
* too late: the share of deliveries that reached their robot after the sample they
  were meant for (the first sample at least T/2 after they were sent,
  agents.neighbours), counted by each robot and written in the `end` record of its own
  log (``agent-<id>.msgpack``), with the latency of its first deliveries.

A robot whose process was killed writes no `end` record: its deliveries are not
counted. `summary.json` of every async launch and `bench/scale.py` use `run_timing`.
The logs are streamed, keeping only these figures: a run log of hundreds of MB is read
in bounded memory.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from zenform.agents.runtime import LOG_PREFIX
from zenform.world.runlog import LOG_NAME, gc_paused


@dataclass(frozen=True)
class RunTiming:
    """The timing of one async run (None where nothing was recorded or gathered).

    Attributes:
        lateness_p50: median lateness of a control step, x T.
        lateness_p99: its 99th percentile, x T.
        steps: the steps those percentiles are of.
        too_late: deliveries after the sample they were meant for, over all deliveries.
        deliveries: the deliveries counted (robots that ended).
        delivery_p50: median delay from a neighbour's sample to the decoded delivery, s.
        delivery_p99: its 99th percentile, s.
    """

    lateness_p50: float | None
    lateness_p99: float | None
    steps: int
    too_late: float | None
    deliveries: int
    delivery_p50: float | None
    delivery_p99: float | None

    def summary(self) -> dict[str, Any]:
        """summary.json's ``lateness`` (x T) and ``too_late`` (a fraction of deliveries)."""
        return {
            "lateness": {"p50": self.lateness_p50, "p99": self.lateness_p99, "steps": self.steps},
            "too_late": self.too_late,
            "deliveries_timed": self.deliveries,
        }


def _percentiles(values: list[float], scale: float) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    p50, p99 = np.percentile(np.asarray(values, dtype=float), [50, 99]) * scale
    return float(p50), float(p99)


def _records(path: Path, kind: str) -> Iterator[dict[str, Any]]:
    """The records of `kind` in a log, streamed; a torn or corrupt tail ends them."""
    if not path.exists():
        return
    with open(path, "rb") as f, gc_paused():
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False)
        try:
            for record in unpacker:
                if not isinstance(record, dict):
                    return
                if record.get("kind") == kind:
                    yield record
        except (msgpack.UnpackException, ValueError):
            return


def run_timing(out: Path, T: float, n: int, latencies: bool = True) -> RunTiming:
    """The timing of the async run in directory `out` of `n` robots at period `T` (s).

    Without `latencies` the delivery latencies (up to 50,000 a robot) are not gathered
    and the delivery percentiles are None.
    """
    lateness = [float(r["lateness"]) for r in _records(out / LOG_NAME, "timing")]
    latency: list[float] = []
    arrivals = late = 0
    for robot in range(n):
        # one `end` record per process that ran the robot (a restart adds one)
        for record in _records(out / f"{LOG_PREFIX}{robot}.msgpack", "end"):
            if latencies:
                latency.extend(record.get("latency", []))
            arrivals += int(record.get("arrivals", 0))
            late += int(record.get("late_arrivals", 0))
    late_p50, late_p99 = _percentiles(lateness, 1.0 / T)
    delivery_p50, delivery_p99 = _percentiles(latency, 1.0)
    return RunTiming(
        lateness_p50=late_p50,
        lateness_p99=late_p99,
        steps=len(lateness),
        too_late=late / arrivals if arrivals else None,
        deliveries=arrivals,
        delivery_p50=delivery_p50,
        delivery_p99=delivery_p99,
    )
