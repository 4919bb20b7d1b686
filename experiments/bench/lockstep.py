"""Lockstep steps/s over Zenoh: the paper's Fig. 2 case as 15 processes, stepped by the world.

What it measures: `zenform launch paper_fig2.toml --set run.mode="lockstep"` with
stop_when_formed off, for `--steps` steps (default 600, i.e. 60 s of simulated time;
the swarm is in stage two for most of it). Each step is four messages per robot through
the world (pose, broadcast, deliveries, command), all 14 agents and the world on this
machine. Steps/s is steps over the wall time the world spent stepping (start-up and
shutdown left out: `summary.json`'s `wall_seconds`). Median of `--repeats` runs.

Target: >= 100 steps/s at n = 14.

Run: `.venv/bin/python experiments/bench/lockstep.py [--steps N] [--repeats R]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

from zenform.experiments.run.config import load_config
from zenform.experiments.run.launch import launch

FIG2 = Path(__file__).resolve().parents[1] / "configs" / "paper_fig2.toml"
TARGET = 100.0  # steps/s


def main(steps: int, repeats: int) -> None:
    """Launch the lockstep run `repeats` times and print steps/s."""
    rates = []
    for r in range(repeats):
        config = load_config(
            FIG2,
            [
                'run.mode="lockstep"',
                "run.stop_when_formed=false",
                f"run.duration={steps * 0.1:.1f}",
            ],
        )
        with tempfile.TemporaryDirectory() as tmp:
            summary = launch(config, Path(tmp) / "run", quiet=True)
        rate = summary["steps"] / summary["wall_seconds"]
        rates.append(rate)
        print(
            f"run {r + 1}: {summary['steps']} steps in {summary['wall_seconds']:.2f} s: "
            f"{rate:.0f} steps/s (formed: {summary['formed']}, rows {summary['rows']})",
            flush=True,
        )
    median = statistics.median(rates)
    print(f"{os.cpu_count()} cores; n = 14")
    print(f"lockstep steps/s: {median:.0f} (median of {repeats}; min {min(rates):.0f}, "
          f"max {max(rates):.0f})")  # fmt: skip
    print(f"target >= {TARGET:.0f} steps/s: {'met' if median >= TARGET else 'NOT met'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    main(args.steps, args.repeats)
