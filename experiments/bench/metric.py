"""The formation metric at scale: ms per `fit_lattice` evaluation, and its peak memory.

What it measures: `world.formation.fit_lattice(points, 1, 1, K)` with K = round(sqrt(n))
at n = 100, 1000 and 10,000, for a formed swarm (robots on a rotated lattice, 1 cm of
noise, shuffled ids) and an unformed one (uniform in a box of 0.4 robots/m²): the
median and range of `--repeats` calls, and the peak of memory numpy allocates during
one call (tracemalloc). A run evaluates the metric every `run.metric_period` (10 steps).

Run: `.venv/bin/python experiments/bench/metric.py [--repeats R]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import tracemalloc

import numpy as np

from zenform.world.formation import fit_lattice

SIZES = (100, 1000, 10_000)
NOISE = 0.01  # m, of the formed swarm
DENSITY = 0.4  # robots per m², of the unformed swarm
TURN = 0.3  # rad, of the formed swarm's lattice


def formed(n: int, rng: np.random.Generator) -> np.ndarray:
    """Robots on a turned lattice of row length round(sqrt(n)), shuffled, with noise."""
    K = round(math.sqrt(n))
    i = np.arange(n)
    sites = np.column_stack((i % K, i // K)).astype(float)
    c, s = math.cos(TURN), math.sin(TURN)
    points = sites @ np.array([[c, s], [-s, c]]) + rng.normal(0.0, NOISE, (n, 2))
    return points[rng.permutation(n)]


def unformed(n: int, rng: np.random.Generator) -> np.ndarray:
    """Robots uniform in a square of DENSITY robots/m²."""
    return rng.uniform(0.0, math.sqrt(n / DENSITY), (n, 2))


def main() -> None:
    """Time every case and print one line each."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"fit_lattice, median (range) of {args.repeats} calls, peak memory of one call")
    for n in SIZES:
        for label, make in (("formed", formed), ("unformed", unformed)):
            points, K = make(n, rng), round(math.sqrt(n))
            tracemalloc.start()
            fit = fit_lattice(points, 1.0, 1.0, K)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            times = []
            for _ in range(args.repeats):
                started = time.perf_counter()
                fit_lattice(points, 1.0, 1.0, K)
                times.append((time.perf_counter() - started) * 1e3)
            print(
                f"n = {n:6d} {label:8s}: {statistics.median(times):8.1f} ms "
                f"({min(times):.1f} to {max(times):.1f})  peak {peak / 1e6:7.1f} MB  "
                f"error {fit.error:.4f} m"
            )


if __name__ == "__main__":
    main()
