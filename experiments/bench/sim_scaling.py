"""Scaling of the in-process simulator: steps/s of `world.sim.Simulator` against n.

What it measures: the wall-clock cost of `Simulator.advance()` (neighbour sets from the
k-d tree, one step of the law per robot, integration) for several swarm sizes n at
constant density, and whether the cost per robot-step stays flat as n grows. The
target is that the per-robot cost at n = 1600 is at most twice that at n = 100. The
formation metric, logging and plotting are not timed: only `advance()` is.

How:

* Constant density: the initial positions are uniform in a square of side
  sqrt(n / density), so the mean number of neighbours within r is the same for every n
  (up to the border, which is a smaller share of a larger square). The default density,
  0.4 robots/m², gives about 9-11 neighbours at k = 0 for r = 3 m, and
  `world.initial.draw_initial` finds a connected draw in a few tries even at n = 1600.
* The law runs with s1 = s2 = 1 m, T = 0.1 s, v0 = 0.2 m/s, vmax = 2 m/s, and
  K_i(0) uniform in 1..10 for every n.
* The neighbour count changes as the swarm moves (robots first cluster, then spread out
  along lines), so every size times the same stretch of simulated time: a fresh
  simulator from the same initial conditions, `--warmup` untimed steps, then `--steps`
  timed `advance()` calls, timed with `time.perf_counter`. One such window is a loop.
* Each repeat runs as many loops as it takes for its timed total to reach `--min-time`
  seconds (the count is calibrated once per size, so small swarms loop more), and the
  reported cost is the median over `--repeats` repeats. The repeats go round-robin over
  the sizes, so a change in the machine's load falls on every size alike. Setting up a
  simulator and its warm-up steps are outside the timed part. Python's garbage collector
  stays on, as it is in a real run.
* Besides the median it prints the spread of the repeats and the process CPU time over
  the wall time of the timed steps: a cpu/wall well below 1 means other processes took
  the CPU, and the wall-clock figures are then inflated and noisy.

Run it as `.venv/bin/python experiments/bench/sim_scaling.py` (options: `--sizes 100 400
1600 --steps N --repeats R --seed S`, and `--warmup`, `--min-time`, `--density`). It is a
benchmark, not a test: it prints a table and whether the target is met, and exits 0
either way.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy

from zenform.agents.law import LawParams
from zenform.world.initial import InitialConditions, draw_initial
from zenform.world.sim import Simulator

R = 3.0  # m, communication radius
S1 = 1.0  # m, spacing along a row
S2 = 1.0  # m, spacing between rows
T = 0.1  # s, sampling period
V0 = 0.2  # m/s, speed of the formation
VMAX = 2.0  # m/s, speed limit of a robot
K_RANGE = (1, 10)  # K_i(0) uniform in this inclusive range, the same for every n

DEFAULT_SIZES = (100, 400, 1600)
DEFAULT_DENSITY = 0.4  # robots per m²: ~9-11 neighbours within R at k = 0
DEFAULT_STEPS = 30  # timed steps per loop: ~2 s at n = 1600 on one core
DEFAULT_WARMUP = 5
DEFAULT_REPEATS = 5
DEFAULT_MIN_TIME = 2.0  # s of timed work per repeat, reached by looping the window
DEFAULT_SEED = 1

TARGET_SMALL, TARGET_LARGE, TARGET_RATIO = 100, 1600, 2.0


@dataclass
class SizeBench:
    """One swarm size: its start, its loop count and the timings of its repeats.

    Attributes:
        n: number of robots.
        side: side of the square of the initial positions, m.
        draw_s: wall time of `draw_initial` (including its redraws), s.
        params: the law's parameters.
        initial: the initial conditions every loop starts from.
        loops: timed windows per repeat.
        mean_neighbours: mean neighbours per robot over the timed steps.
        wall: per repeat, the wall time of one `advance()`, s.
        cpu: per repeat, the process CPU time of one `advance()`, s.
    """

    n: int
    side: float
    draw_s: float
    params: LawParams
    initial: InitialConditions
    loops: int
    mean_neighbours: float
    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    @property
    def step_s(self) -> float:
        """Median over repeats of the wall time of one `advance()`, s."""
        return statistics.median(self.wall)

    @property
    def steps_per_s(self) -> float:
        """Simulator steps per second (median)."""
        return 1.0 / self.step_s

    @property
    def us_per_robot_step(self) -> float:
        """Microseconds per robot per step (median)."""
        return self.step_s / self.n * 1e6

    @property
    def spread(self) -> float:
        """(slowest - fastest repeat) / median, a measure of the noise."""
        return (max(self.wall) - min(self.wall)) / self.step_s

    @property
    def cpu_share(self) -> float:
        """CPU time over wall time of the timed steps; well below 1 means a busy machine."""
        return sum(self.cpu) / sum(self.wall)


def law_params(n: int) -> LawParams:
    """The law's parameters for a swarm of n robots."""
    return LawParams(n=n, s1=S1, s2=S2, T=T, v0=V0, vmax=VMAX)


def initial_conditions(n: int, density: float, seed: int) -> tuple[InitialConditions, float]:
    """A connected uniform start of n robots at the given density.

    Args:
        n: number of robots.
        density: robots per m²; the square's side is sqrt(n / density).
        seed: the run's seed.

    Returns:
        The initial conditions and the side of the square, m.
    """
    side = math.sqrt(n / density)
    ic = draw_initial(n, R, seed, K_range=K_RANGE, area=(side, side))
    return ic, side


def time_window(
    params: LawParams, ic: InitialConditions, warmup: int, steps: int
) -> tuple[float, float, int]:
    """Time `steps` calls of `advance()` after `warmup` untimed ones, from a fresh simulator.

    Args:
        params: the law's parameters.
        ic: the initial conditions (every call starts from them, so runs are identical).
        warmup: untimed steps first.
        steps: timed steps.

    Returns:
        The timed wall time (s), the timed process CPU time (s), and the directed links
        summed over the timed steps.
    """
    sim = Simulator(params, R, ic)
    for _ in range(warmup):
        sim.advance()
    links = 0
    advance = sim.advance
    cpu = time.process_time()
    start = time.perf_counter()
    for _ in range(steps):
        links += advance().links
    wall = time.perf_counter() - start
    return wall, time.process_time() - cpu, links


def prepare(
    n: int, *, steps: int, warmup: int, min_time: float, density: float, seed: int
) -> SizeBench:
    """Draw the start of one size; one calibration window sets its loops per repeat.

    Args:
        n: number of robots.
        steps: timed steps per loop.
        warmup: untimed steps before each loop.
        min_time: seconds of timed work per repeat; the window is looped to reach it.
        density: robots per m².
        seed: the run's seed.

    Returns:
        The size, with no repeat run yet.
    """
    t0 = time.perf_counter()
    ic, side = initial_conditions(n, density, seed)
    draw_s = time.perf_counter() - t0
    params = law_params(n)
    calibration, _, links = time_window(params, ic, warmup, steps)  # also warms caches
    return SizeBench(
        n=n,
        side=side,
        draw_s=draw_s,
        params=params,
        initial=ic,
        loops=max(1, math.ceil(min_time / calibration)),
        mean_neighbours=links / (steps * n),
    )


def run_repeat(bench: SizeBench, *, steps: int, warmup: int) -> None:
    """Run one repeat (`bench.loops` windows) and record its time per step."""
    wall = cpu = 0.0
    for _ in range(bench.loops):
        w, c, _ = time_window(bench.params, bench.initial, warmup, steps)
        wall, cpu = wall + w, cpu + c
    bench.wall.append(wall / (bench.loops * steps))
    bench.cpu.append(cpu / (bench.loops * steps))


def environment() -> list[str]:
    """Lines describing the interpreter, the libraries and the machine."""
    return [
        f"python {platform.python_version()} ({platform.python_implementation()}), "
        f"numpy {np.__version__}, scipy {scipy.__version__}",
        f"machine: {platform.machine()} {platform.system()} {platform.release()}, "
        f"CPU count {os.cpu_count()}",
    ]


def table(results: Sequence[SizeBench]) -> list[str]:
    """The results as a fixed-width table, ratios against the smallest n."""
    base = min(results, key=lambda res: res.n).us_per_robot_step
    lines = [
        f"{'n':>6} {'side m':>7} {'loops':>5} {'steps/s':>9} {'µs/robot-step':>14} "
        f"{'neighbours':>10} {'ratio':>6} {'spread %':>8} {'cpu/wall':>8}"
    ]
    for res in results:
        lines.append(
            f"{res.n:>6} {res.side:>7.1f} {res.loops:>5} {res.steps_per_s:>9.2f} "
            f"{res.us_per_robot_step:>14.2f} {res.mean_neighbours:>10.2f} "
            f"{res.us_per_robot_step / base:>6.2f} {res.spread * 100:>8.1f} "
            f"{res.cpu_share:>8.2f}"
        )
    return lines


def verdict(results: Sequence[SizeBench]) -> str:
    """One line: whether the per-robot cost at 1600 is at most twice that at 100."""
    by_n = {res.n: res for res in results}
    if TARGET_SMALL in by_n and TARGET_LARGE in by_n:
        small, large = by_n[TARGET_SMALL], by_n[TARGET_LARGE]
        label = "target"
    else:
        small, large = by_n[min(by_n)], by_n[max(by_n)]
        label = f"sizes {TARGET_SMALL} and {TARGET_LARGE} not both run; by analogy"
    ratio = large.us_per_robot_step / small.us_per_robot_step
    met = "MET" if ratio <= TARGET_RATIO else "NOT MET"
    return (
        f"{label}: per-robot cost at n = {large.n} is {ratio:.2f}x that at n = {small.n} "
        f"(limit {TARGET_RATIO:g}x): {met}"
    )


def main(
    sizes: Sequence[int] = DEFAULT_SIZES,
    *,
    steps: int = DEFAULT_STEPS,
    warmup: int = DEFAULT_WARMUP,
    repeats: int = DEFAULT_REPEATS,
    min_time: float = DEFAULT_MIN_TIME,
    density: float = DEFAULT_DENSITY,
    seed: int = DEFAULT_SEED,
) -> int:
    """Run the benchmark and print its table.

    Args:
        sizes: the swarm sizes n.
        steps: timed `advance()` calls per loop (the same simulated window for every n).
        warmup: untimed steps before each loop.
        repeats: repeats per size; the median is reported.
        min_time: seconds of timed work per repeat (the window is looped to reach it).
        density: robots per m² of the initial square.
        seed: the run's seed.

    Returns:
        The exit status, 0.
    """
    for line in environment():
        print(line)
    print(
        f"r = {R:g} m, s1 = {S1:g} m, s2 = {S2:g} m, T = {T:g} s, v0 = {V0:g} m/s, "
        f"vmax = {VMAX:g} m/s, K0 in {K_RANGE[0]}..{K_RANGE[1]}, density = {density:g} /m², "
        f"seed = {seed}"
    )
    print(
        f"timed: steps {warmup}..{warmup + steps - 1} of a fresh simulator per loop, "
        f"loops to >= {min_time:g} s per repeat, median of {repeats} repeats"
    )
    results = []
    for n in sizes:
        bench = prepare(
            n, steps=steps, warmup=warmup, min_time=min_time, density=density, seed=seed
        )
        print(
            f"  n = {n}: connected start drawn in {bench.draw_s * 1e3:.1f} ms, "
            f"{bench.loops} loop(s) per repeat",
            flush=True,
        )
        results.append(bench)
    # Round-robin over the sizes, so a change in the machine's load hits every size alike.
    for _ in range(repeats):
        for bench in results:
            run_repeat(bench, steps=steps, warmup=warmup)
    print()
    for line in table(results):
        print(line)
    print()
    print(verdict(results))
    return 0


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line's options."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="timed steps per loop")
    parser.add_argument("--warmup", type=int, default=DEFAULT_WARMUP, help="untimed steps first")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    parser.add_argument(
        "--min-time", type=float, default=DEFAULT_MIN_TIME, help="timed seconds per repeat"
    )
    parser.add_argument("--density", type=float, default=DEFAULT_DENSITY, help="robots per m²")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args(argv)
    if min(args.sizes) < 2 or args.steps < 1 or args.warmup < 0 or args.repeats < 1:
        parser.error("need sizes >= 2, steps >= 1, warmup >= 0, repeats >= 1")
    if args.min_time < 0 or args.density <= 0:
        parser.error("need min-time >= 0 and density > 0")
    return args


def cli(argv: Sequence[str] | None = None) -> int:
    """Parse the command line and run `main`."""
    args = parse_args(argv)
    return main(
        args.sizes,
        steps=args.steps,
        warmup=args.warmup,
        repeats=args.repeats,
        min_time=args.min_time,
        density=args.density,
        seed=args.seed,
    )


if __name__ == "__main__":
    sys.exit(cli())
