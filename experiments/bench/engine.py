"""Engine speed: robot-steps per second of the fast and the reference engine, side by side.

What it measures, for n = 100, 1000 and 10,000 robots at a constant density of
0.4 robots/m² (experiments/configs/faults/base-n30.toml scaled: K̄ = 10, r = 3 m):

- lockstep, fault-free: the synchronous simulator, `zenform sim` with `run.mode =
  "lockstep"`, the paper's robot;
- events, fault-free and with 20 % loss: the event simulator (`run.mode = "async"`),
  the robust robot.

Each engine runs the same start for the same simulated time, in this process (one core),
with stop_when_formed off and the formation metric evaluated once, at the end; that one
evaluation is timed on its own and left out, so the figure is the engine's: the law,
the neighbourhoods, the channel, the clocks and the bookkeeping of the run. Each figure
is the median of `--repeats` runs, with the range. The reference is run for fewer steps
where it would take minutes (its steps are the same work from the same start).

Warm-up: the fast engine compiles its kernels once per machine (numba caches them on
disk) and loads them once per process; both are printed apart, measured in fresh
processes (compile: with an empty NUMBA_CACHE_DIR).

Run: `.venv/bin/python experiments/bench/engine.py [--sizes 100 1000 10000] [--repeats 3]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from experiments.config import load_config
from experiments.simulate import run_sim
from world.formation import fit_lattice

BASE = Path(__file__).resolve().parents[1] / "configs" / "faults" / "base-n30.toml"
DENSITY = 0.4  # robots per m²
ROBOT_STEPS = {"fast": 2_000_000, "reference": 100_000}  # work per timed run, about


@dataclass(frozen=True)
class Case:
    """One row of the table: a timing, a size, the faults."""

    mode: str
    n: int
    loss: float

    def overrides(self, engine: str, seconds: float) -> list[str]:
        """The config overrides of this case on `engine` for `seconds` simulated."""
        side = math.sqrt(self.n / DENSITY)
        variant = "paper" if self.mode == "lockstep" else "robust"
        return [
            f"swarm.n={self.n}",
            f"swarm.area=[{side:.3f}, {side:.3f}]",
            f'run.mode="{"lockstep" if self.mode == "lockstep" else "async"}"',
            f'run.engine="{engine}"',
            f'agent.variant="{variant}"',
            "run.stop_when_formed=false",
            f"run.duration={seconds}",
            f"run.metric_period={seconds}",
            f"faults.loss={self.loss}",
        ]


def timed_run(case: Case, engine: str) -> tuple[float, int]:
    """One run: (wall seconds of the engine, robot-steps)."""
    T = 0.1
    seconds = max(2, round(ROBOT_STEPS[engine] / case.n)) * T
    config = load_config(BASE, case.overrides(engine, seconds))
    started = time.perf_counter()
    summary = run_sim(config, None)
    wall = time.perf_counter() - started
    metric = time.perf_counter()
    fit_lattice(summary["final_positions"], 1.0, 1.0, 10)
    wall -= time.perf_counter() - metric  # the one metric evaluation, left out
    return wall, round(case.n * summary["final_time"] / T)


def rate(case: Case, engine: str, repeats: int) -> tuple[float, float, float]:
    """Robot-steps per second: median, lowest, highest of `repeats` runs."""
    rates = []
    for _ in range(repeats):
        wall, steps = timed_run(case, engine)
        rates.append(steps / wall)
    return statistics.median(rates), min(rates), max(rates)


WARM_UP = """
import time; t = time.perf_counter()
from experiments.config import load_config
from experiments.simulate import run_sim
config = load_config({base!r}, ["swarm.n=30", "run.duration=0.2", 'run.mode="{mode}"'])
run_sim(config, None)
print(time.perf_counter() - t)
"""


def warm_up(mode: str, cache: str | None) -> float:
    """Seconds for a fresh process to import, compile or load the kernels and run 2 steps."""
    env = dict(os.environ)
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = cache
    code = WARM_UP.format(base=str(BASE), mode=mode)
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)
    return float(out.stdout.decode().split()[-1])


def main(sizes: list[int], repeats: int) -> None:
    """Print the table: both engines, each case, and the ratio."""
    print(f"engines, one core, median of {repeats} (range); load average {os.getloadavg()}")
    for mode in ("lockstep", "async"):
        with tempfile.TemporaryDirectory() as empty:
            compiled = warm_up(mode, empty)
        loaded = warm_up(mode, None)
        print(f"{mode}: first process on a machine (compiles) {compiled:.1f} s, "
              f"later processes (load the cache) {loaded:.1f} s")  # fmt: skip
    header = f"{'case':<24}{'fast robot-steps/s':>30}{'reference':>28}{'ratio':>8}"
    print(header)
    per_robot: dict[tuple[str, float], dict[int, float]] = {}
    for mode, loss in (("lockstep", 0.0), ("events", 0.0), ("events", 0.2)):
        for n in sizes:
            case = Case(mode, n, loss)
            fast = rate(case, "fast", repeats)
            ref = rate(case, "reference", repeats if n <= 1000 else 1)
            per_robot.setdefault((mode, loss), {})[n] = 1.0 / fast[0]
            name = f"{mode} n={n} loss={loss:.0%}"
            print(
                f"{name:<24}{fast[0]:>12,.0f} ({fast[1]:,.0f}-{fast[2]:,.0f})"
                f"{ref[0]:>12,.0f} ({ref[1]:,.0f}-{ref[2]:,.0f}){fast[0] / ref[0]:>7.1f}x"
            )
    for (mode, loss), costs in per_robot.items():
        if 1000 in costs and 10_000 in costs:
            print(f"{mode} loss={loss:.0%}: cost per robot-step at n = 10,000 is "
                  f"{costs[10_000] / costs[1000]:.2f}x that at n = 1000")  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10_000])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    main(args.sizes, args.repeats)
