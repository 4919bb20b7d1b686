"""Event simulator speed: how fast a sweep can run asynchronous, faulty cases.

What it measures: `zenform sim` of `experiments/configs/faults/loss-10.toml` (robust
variant, 10 % loss) with stop_when_formed off for `--seconds` of simulated time, at
n = 14 (K̄ = 6) and n = 30 (K̄ = 10); every sample of every robot is one step of the
law, its broadcast goes through the channel to each robot in range, and each robot gets
a tick per period. Figures: robot-steps per wall second and simulated seconds per wall
second, the median of `--repeats` runs, on one core.

A sweep of 30 seeds x 16 cells x 2 variants runs in (simulated seconds / rate) core-seconds:
this is what decides how many cells a sweep can afford.

Run: `.venv/bin/python experiments/bench/eventsim.py [--seconds S] [--repeats R]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim

LOSS_10 = Path(__file__).resolve().parents[1] / "configs" / "faults" / "loss-10.toml"
SWARMS = {14: ["swarm.K0=[6,6]"], 30: ["swarm.K0=[10,10]", "swarm.area=[9.0,9.0]"]}


def main(seconds: float, repeats: int) -> None:
    """Run each swarm `repeats` times and print its rates."""
    print(f"event simulator, loss-10, robust, {seconds:g} s simulated, median of {repeats}")
    for n, sets in SWARMS.items():
        config = load_config(
            LOSS_10,
            [f"swarm.n={n}", *sets, "run.stop_when_formed=false", f"run.duration={seconds}"],
        )
        walls = []
        for _ in range(repeats):
            started = time.perf_counter()
            summary = run_sim(config, None)
            walls.append(time.perf_counter() - started)
        wall = statistics.median(walls)
        steps = n * summary["final_time"] / config.params.T
        print(
            f"n = {n:3d}: {steps / wall:9.0f} robot-steps/s  "
            f"{summary['final_time'] / wall:6.1f} simulated s per wall s  "
            f"({wall:.2f} s wall for {summary['final_time']:.0f} s)"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    main(args.seconds, args.repeats)
