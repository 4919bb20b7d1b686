"""Where an async run's late steps are: in time, across robots, all together or alone.

Reads the world log's `timing` records of a run directory (a launch's `--out`, or
`scale.py --keep DIR`) and prints:

* the lateness distribution (p50, p90, p99, p99.9, max, × T) and the share of steps
  later than 0.05 T and 0.1 T;
* p99 over each second of the run: a start-up transient shows as early seconds;
* the late steps by robot: whether a few robots hold most of them;
* whether the late steps come together: for each step later than 0.1 T, how many other
  robots' steps within ±`--window` ms of it were also later than 0.05 T. Steps late
  together point at the machine (every process waiting for a CPU at once: a burst of
  the world's or the agents' work); a step late alone points at its own process (a
  collection, a cold wake-up, its loop busy with something else).

Run: `.venv/bin/python experiments/bench/lateness.py RUN_DIR [--T 0.1] [--window 5]`.
A benchmark's reader, not a test: it prints and exits 0.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import msgpack
import numpy as np

from zenform.world.runlog import LOG_NAME

LATE = 0.1  # × T: the target's line
SOMEWHAT_LATE = 0.05  # × T: counted as late beside a late step


def read_timing(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t of each step in s, its robot, its lateness in s), by t."""
    t, robot, late = [], [], []
    with open(run / LOG_NAME, "rb") as f:
        for record in msgpack.Unpacker(f, raw=False, strict_map_key=False):
            if isinstance(record, dict) and record.get("kind") == "timing":
                t.append(record["t"])
                robot.append(record["agent"])
                late.append(record["lateness"])
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], np.asarray(robot)[order], np.asarray(late)[order]


def report(run: Path, T: float, window: float) -> None:
    """Print the lateness of the run in `run` (period T, s; window, s)."""
    t, robot, late = read_timing(run)
    if len(t) == 0:
        print(f"{run}: no timing records")
        return
    x = late / T
    q = np.percentile(x, [50, 90, 99, 99.9])
    print(f"{run}: {len(x)} steps of {len(np.unique(robot))} robots over {t[-1] - t[0]:.1f} s")
    print(
        f"lateness (xT): p50 {q[0]:.3f}  p90 {q[1]:.3f}  p99 {q[2]:.3f}  p99.9 {q[3]:.3f}  "
        f"max {x.max():.3f};  > {SOMEWHAT_LATE} T: {np.mean(x > SOMEWHAT_LATE):.2%}, "
        f"> {LATE} T: {np.mean(x > LATE):.2%}"
    )
    second = np.floor(t - t[0]).astype(int)
    cells = []
    for s in range(second.max() + 1):
        xs = x[second == s]
        if len(xs):
            cells.append(f"{s}:{np.percentile(xs, 99):.2f}")
    print("p99 by second of the run: " + " ".join(cells))
    late_ones = x > LATE
    if not late_ones.any():
        return
    by_robot = np.bincount(robot[late_ones])
    top = np.sort(by_robot)[::-1]
    share10 = top[:10].sum() / late_ones.sum()
    print(
        f"late steps (> {LATE} T) by robot: {np.count_nonzero(by_robot)} robots have some; "
        f"the 10 with most hold {share10:.0%}; most {top[0]}"
    )
    somewhat = x > SOMEWHAT_LATE
    lo = np.searchsorted(t, t[late_ones] - window)
    hi = np.searchsorted(t, t[late_ones] + window, side="right")
    cum = np.concatenate([[0], np.cumsum(somewhat)])
    together = cum[hi] - cum[lo] - 1  # the step itself is somewhat late
    total = hi - lo - 1
    print(
        f"beside each late step (±{window * 1e3:.0f} ms): other steps p50 {np.median(total):.0f}, "
        f"of them > {SOMEWHAT_LATE} T: p50 {np.median(together):.0f}, "
        f"p90 {np.percentile(together, 90):.0f}; alone (none): {np.mean(together == 0):.0%}"
    )


def main() -> None:
    """Parse the arguments and report each run."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--T", type=float, default=0.1, help="the period, s")
    parser.add_argument("--window", type=float, default=5.0, help="ms either side")
    args = parser.parse_args()
    for run in args.runs:
        report(run, args.T, args.window / 1e3)


if __name__ == "__main__":
    main()
