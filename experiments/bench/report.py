"""`zenform report` at scale: its wall time on a 1000-robot, 2,000-s run's default log.

What it measures: a synthetic run (tests/fakeruns.py `large_run`: robots moving from a
random start onto a lattice, logged with the real LogWriter, record functions and the
default 200 MB LogPolicy of a run of that size) is written once; then the time of
loading it (`load_run`) and of the whole report (every figure, the GIF, report.md),
the median and range of `--repeats` reports.

Run: `.venv/bin/python experiments/bench/report.py [--n N] [--seconds S] [--repeats R]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from zenform.experiments.analysis.report import write_report
from zenform.experiments.analysis.runs import load_run

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from fakeruns import large_run  # a test helper, not a package

MB = 1e6  # bytes


def main() -> None:
    """Write the synthetic run, then time the loader and the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--seconds", type=float, default=2000.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--keep", type=Path, help="write the run here and keep it")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "run"
        started = time.perf_counter()
        large_run(out, args.n, args.seconds)
        size = (out / "log.msgpack").stat().st_size
        print(
            f"synthetic run: n = {args.n}, {args.seconds:g} s, log {size / MB:.0f} MB "
            f"(written in {time.perf_counter() - started:.0f} s)"
        )
        started = time.perf_counter()
        run = load_run(out)
        print(
            f"load_run: {time.perf_counter() - started:.1f} s "
            f"({len(run.poses)} pose samples, {len(run.deliveries):,} delivery decisions)"
        )
        walls = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            write_report(out, say=lambda _line: None)
            walls.append(time.perf_counter() - started)
        print(
            f"zenform report: {statistics.median(walls):.1f} s median "
            f"({min(walls):.1f} to {max(walls):.1f}) of {args.repeats}"
        )


if __name__ == "__main__":
    main()
