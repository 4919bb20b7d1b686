"""One engine case on two checkouts, in interleaved pairs: is the new code slower?

Each run is a fresh process with PYTHONPATH at its checkout (and the checkout's own
NUMBA_CACHE_DIR), `experiments/bench/engine.py`'s `timed_run` of the case after one
short untimed run that loads the kernels. The two checkouts alternate within a pair,
and which goes first alternates between pairs: this VM's speed moves 2x within
minutes, and a ratio of runs minutes apart would measure that. Each pair's ratio is
the new checkout's robot-steps per CPU second over the old one's.

Run: `.venv/bin/python experiments/bench/ab.py OLD NEW [--n 1000] [--loss 0.2]
[--pairs 3] [--set agent.keep_connected=true]` (OLD, NEW: worktree roots; the default
case is engine.py's: events, the robust robot without keep_connected, whose later
--set overrides win). A benchmark, not a test: it prints its figures and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from zenform.experiments.bench import tree_env

RUN = """
import json
from zenform.experiments.bench import engine
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim

extra = {extra!r}


class Case(engine.Case):
    def overrides(self, engine_name, seconds):
        return super().overrides(engine_name, seconds) + extra


case = Case("events", {n}, {loss})
run_sim(load_config(engine.BASE, case.overrides("fast", 0.5)), None)  # load the kernels
wall, cpu, steps, degree = engine.timed_run(case, "fast")
print(json.dumps({{"wall": wall, "cpu": cpu, "steps": steps, "degree": degree}}))
"""


def run(root: Path, n: int, loss: float, extra: list[str]) -> dict[str, float]:
    """One timed run in a fresh process on the checkout at `root`."""
    env = {**tree_env(root), "NUMBA_CACHE_DIR": str(root / ".numba-cache")}
    code = RUN.format(n=n, loss=loss, extra=extra)
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=root, check=True, capture_output=True
    )
    return json.loads(out.stdout.decode().splitlines()[-1])


def main(old: Path, new: Path, n: int, loss: float, pairs: int, extra: list[str]) -> None:
    """Print each run and the pairs' ratios (new over old, per CPU second)."""
    print(f"n = {n}, loss = {loss:.0%}, {extra or 'engine.py case'}; load {os.getloadavg()}")
    ratios = []
    for pair in range(pairs):
        order = [("old", old), ("new", new)] if pair % 2 == 0 else [("new", new), ("old", old)]
        rates = {}
        for name, root in order:
            r = run(root, n, loss, extra)
            rates[name] = r["steps"] / r["cpu"]
            wall = r["steps"] / r["wall"]
            print(f"pair {pair} {name}: {rates[name]:,.0f} robot-steps per CPU s "
                  f"({wall:,.0f} per wall s), {r['degree']:.1f} neighbours")  # fmt: skip
        ratios.append(rates["new"] / rates["old"])
        print(f"pair {pair}: new / old = {ratios[-1]:.3f}")
    listed = ", ".join(f"{q:.3f}" for q in ratios)
    print(f"ratios {listed}; median {statistics.median(ratios):.3f}; load {os.getloadavg()}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--loss", type=float, default=0.2)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--set", action="append", default=[], dest="extra")
    args = parser.parse_args()
    main(args.old.resolve(), args.new.resolve(), args.n, args.loss, args.pairs, args.extra)
