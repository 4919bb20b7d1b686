"""Engine speed: robot-steps per second of the fast and the reference engine, side by side.

What it measures, for n = 100, 1000 and 10,000 robots at a constant density of
0.4 robots/m² (experiments/configs/faults/base-n30.toml scaled: K̄ = 10, r = 3 m):

- lockstep, fault-free: the synchronous simulator, `zenform sim` with `run.mode =
  "lockstep"`, the paper's robot;
- events, fault-free and with 20 % loss: the event simulator (`run.mode = "async"`),
  the robust robot without `keep_connected`. That option (the robust default since
  issue 14) draws a 1000-robot swarm together: within 60 s of the start a robot has
  ~100 neighbours instead of ~20, so its steps measure a density 5x the one the figure
  is defined at (a robot-step costs about its neighbours). The mean number of
  neighbours within r at the end of each run is printed beside its figure.

Each engine runs the same start for the same simulated time, in this process (one core),
with stop_when_formed off and the formation metric evaluated once, at the end; that one
evaluation is timed on its own and left out, so the figure is the engine's: the law,
the neighbourhoods, the channel, the clocks and the bookkeeping of the run. Each figure
is the median of `--repeats` runs, with the range. The reference is run for fewer steps
where it would take minutes (its steps are the same work from the same start).

Per-robot cost at n = 10,000 against n = 1000 (fast engine, per CPU second): printed
twice, from the runs of the table (n = 1000 simulates 10x longer than n = 10,000 for the
same work, so it ends in a later, less dense phase of the swarm's motion), and over the
same simulated time from the start (the 10,000-robot runs' 20 s), in `--repeats`
interleaved pairs (one 10,000-robot run, then ten of 1000 robots, the same robot-steps
and about as long: the pair's ratio is their CPU per robot-step over the one's), with
the mean neighbours at the end of each, since a robot-step costs about its neighbours.
`--ratios-only` prints these pairs alone. The table's engines run interleaved too
(fast, reference, fast, ...): this VM's speed moves 2x within minutes, and a ratio of
runs minutes apart would measure that.

Warm-up: the fast engine compiles its kernels once per machine (numba caches them on
disk) and loads them once per process; both are printed apart, measured in fresh
processes (compile: with an empty NUMBA_CACHE_DIR).

Run: `.venv/bin/python experiments/bench/engine.py [--sizes 100 1000 10000] [--repeats 3]
[--ratios-only]`.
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

import numpy as np
from scipy.spatial import cKDTree

from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
from zenform.world.formation import fit_lattice

BASE = Path(__file__).resolve().parents[1] / "configs" / "faults" / "base-n30.toml"
DENSITY = 0.4  # robots per m²
ROBOT_STEPS = {"fast": 2_000_000, "reference": 100_000}  # work per timed run, about
CASES = (("lockstep", 0.0), ("events", 0.0), ("events", 0.2))  # timing, loss
T = 0.1  # s, the base config's period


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
            *(["agent.keep_connected=false"] if variant == "robust" else []),
            "run.stop_when_formed=false",
            f"run.duration={seconds}",
            f"run.metric_period={seconds}",
            f"faults.loss={self.loss}",
        ]


def mean_neighbours(positions: list[list[float]], r: float) -> float:
    """Robots within r of a robot, on average over the robots."""
    points = np.asarray(positions, dtype=float)
    pairs = cKDTree(points).query_pairs(r, output_type="ndarray")
    return 2.0 * len(pairs) / len(points)


def simulated_seconds(case: Case, engine: str) -> float:
    """The simulated time of a timed run: about ROBOT_STEPS[engine] robot-steps."""
    return max(2, round(ROBOT_STEPS[engine] / case.n)) * T


def timed_run(
    case: Case, engine: str, seconds: float | None = None
) -> tuple[float, float, int, float]:  # fmt: skip
    """One run: (wall s, CPU s of this process, robot-steps, neighbours at the end).

    `seconds` simulated, by default `simulated_seconds`. The one metric evaluation at
    the end is timed apart and left out.
    """
    if seconds is None:
        seconds = simulated_seconds(case, engine)
    config = load_config(BASE, case.overrides(engine, seconds))
    wall, cpu = time.perf_counter(), time.process_time()
    summary = run_sim(config, None)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    metric_wall, metric_cpu = time.perf_counter(), time.process_time()
    fit_lattice(summary["final_positions"], 1.0, 1.0, 10)
    wall -= time.perf_counter() - metric_wall  # the one metric evaluation, left out
    cpu -= time.process_time() - metric_cpu
    steps = round(case.n * summary["final_time"] / T)
    return wall, cpu, steps, mean_neighbours(summary["final_positions"], config.params.r)


@dataclass(frozen=True)
class Rate:
    """Robot-steps per second of `repeats` runs: per wall second and per CPU second."""

    wall: tuple[float, float, float]  # median, lowest, highest
    cpu: tuple[float, float, float]
    neighbours: float  # within r at the end of a run, the median of the runs


def _rate(walls: list[float], cpus: list[float], degrees: list[float]) -> Rate:
    return Rate(
        (statistics.median(walls), min(walls), max(walls)),
        (statistics.median(cpus), min(cpus), max(cpus)),
        statistics.median(degrees),
    )


def rate(case: Case, engine: str, repeats: int, seconds: float | None = None) -> Rate:
    """The rates of `repeats` runs of `case` on `engine` (`seconds` simulated each)."""
    return rates(case, {engine: repeats}, seconds)[engine]


def rates(case: Case, repeats: dict[str, int], seconds: float | None = None) -> dict[str, Rate]:
    """The rates of each engine's `repeats[engine]` runs of `case`, the engines interleaved.

    One run of each engine in turn, so that a change in the machine's speed (this VM's
    moves 2x within minutes) falls on both engines alike rather than on one.
    """
    runs: dict[str, tuple[list[float], list[float], list[float]]] = {
        engine: ([], [], []) for engine in repeats
    }
    for turn in range(max(repeats.values())):
        for engine, count in repeats.items():
            if turn < count:
                wall, cpu, steps, degree = timed_run(case, engine, seconds)
                walls, cpus, degrees = runs[engine]
                walls.append(steps / wall)
                cpus.append(steps / cpu)
                degrees.append(degree)
    return {engine: _rate(*lists) for engine, lists in runs.items()}


def per_robot_ratios(
    mode: str, loss: float, pairs: int
) -> tuple[list[float], float, float, tuple[float, float]]:  # fmt: skip
    """CPU cost per robot-step at n = 10,000 over that at n = 1000, in interleaved pairs.

    Each pair: one 10,000-robot run, then ten 1000-robot runs over the same simulated
    time from the start, so that both see the same phase of the motion, do the same
    robot-steps and take about as long (a 1000-robot run alone is over in a second, and
    this VM's speed moves within seconds). Returns the pairs' ratios, the neighbours at
    the end (n = 10,000, n = 1000, medians) and the robot-steps per CPU second at both
    (n = 10,000, n = 1000, medians of the pairs).
    """
    seconds = simulated_seconds(Case(mode, 10_000, loss), "fast")
    timed_run(Case(mode, 1000, loss), "fast", 2 * T)  # compiles or loads the kernels
    ratios, big_degrees, small_degrees, big_rates, small_rates = [], [], [], [], []
    for _ in range(pairs):
        _, cpu, steps, degree = timed_run(Case(mode, 10_000, loss), "fast", seconds)
        big_degrees.append(degree)
        small_cpu, small_steps = 0.0, 0
        for _ in range(SMALL_RUNS):
            _, c, s, degree = timed_run(Case(mode, 1000, loss), "fast", seconds)
            small_cpu, small_steps = small_cpu + c, small_steps + s
            small_degrees.append(degree)
        ratios.append((cpu / steps) / (small_cpu / small_steps))
        big_rates.append(steps / cpu)
        small_rates.append(small_steps / small_cpu)
    rates = (statistics.median(big_rates), statistics.median(small_rates))
    return ratios, statistics.median(big_degrees), statistics.median(small_degrees), rates


SMALL_RUNS = 10  # 1000-robot runs to a 10,000-robot one in `per_robot_ratios`


def _cell(r: tuple[float, float, float]) -> str:
    return f"{r[0]:>11,.0f} ({r[1]:,.0f}-{r[2]:,.0f})"


WARM_UP = """
import time; t = time.perf_counter()
import numpy as np
from scipy.spatial import cKDTree

from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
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


PEAK_RSS = """
import sys
from zenform.experiments.cli import main
try:
    code = main(sys.argv[1:])
finally:  # this process's own high-water mark (VmHWM), in kB
    with open("/proc/self/status") as status:
        hwm = next(line for line in status if line.startswith("VmHWM:"))
    print("VmHWM", hwm.split()[1], file=sys.stderr)
sys.exit(code)
"""


def peak_rss(case: Case, seconds: float) -> tuple[float, float, int]:
    """A `zenform sim` of `case` with the default log, in its own process.

    Returns its peak RSS (MB), its wall seconds and the size of its log (bytes). The
    peak is the process's own VmHWM: the ru_maxrss of a child counts the parent's RSS
    when it was spawned (the high-water mark of the memory it left at exec), and this
    process has run 10,000-robot swarms by then.
    """
    with tempfile.TemporaryDirectory() as out:
        sets = [a for o in case.overrides("fast", seconds) for a in ("--set", o)]
        argv = [sys.executable, "-c", PEAK_RSS, "sim", str(BASE), "--quiet", "--out", out]
        started = time.perf_counter()
        proc = subprocess.run(
            [*argv, *sets], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=True
        )
        wall = time.perf_counter() - started
        kb = next(
            int(line.split()[1]) for line in proc.stderr.decode().splitlines()
            if line.startswith("VmHWM ")
        )  # fmt: skip
        log = Path(out) / "log.msgpack"
        size = log.stat().st_size if log.exists() else 0
    return kb / 1024, wall, size


def main(sizes: list[int], repeats: int, modes: tuple[str, ...] = ("lockstep", "events")) -> None:
    """Print the table: both engines, each case, and the ratio."""
    print(f"engines, one process, median of {repeats} (range); load {os.getloadavg()}")
    for mode in ("lockstep" if m == "lockstep" else "async" for m in modes):
        with tempfile.TemporaryDirectory() as empty:
            compiled = warm_up(mode, empty)
        loaded = warm_up(mode, None)
        print(f"{mode}: first process on a machine (compiles) {compiled:.1f} s, "
              f"later processes (load the cache) {loaded:.1f} s")  # fmt: skip
    print("robot-steps per wall second (and per CPU second of this process), median (range)")
    print(f"{'case':<24}{'fast':>29}{'reference':>29}{'ratio':>8}   neighbours at the end "
          "(fast, reference, which runs fewer steps); per CPU s: fast, reference")  # fmt: skip
    per_robot: dict[tuple[str, float], dict[int, Rate]] = {}
    for mode, loss in (c for c in CASES if c[0] in modes):
        for n in sizes:
            case = Case(mode, n, loss)
            both = rates(case, {"fast": repeats, "reference": repeats if n <= 1000 else 1})
            fast, ref = both["fast"], both["reference"]
            per_robot.setdefault((mode, loss), {})[n] = fast
            name = f"{mode} n={n} loss={loss:.0%}"
            print(
                f"{name:<24}{_cell(fast.wall):>29}{_cell(ref.wall):>29}"
                f"{fast.wall[0] / ref.wall[0]:>7.1f}x   "
                f"{fast.neighbours:.1f}, {ref.neighbours:.1f}; {_cell(fast.cpu)}, {_cell(ref.cpu)}",
                flush=True,
            )
    if 10_000 in sizes:
        for mode, loss in (c for c in CASES if c[0] in modes):
            rss, wall, size = peak_rss(Case(mode, 10_000, loss), 20.0)
            print(
                f"{mode} n=10,000 loss={loss:.0%}, 20 s simulated with the default log: "
                f"peak RSS {rss:,.0f} MB, log {size / 1e6:,.1f} MB, {wall:.0f} s wall"
            )
    # The runs above simulate 10x longer at n = 1000 than at 10,000 (the same work), and
    # the swarm is not as dense late as early (the neighbours at the end differ): a
    # robot-step costs about its neighbours. So the cost per robot-step is also compared
    # over the same simulated time from the start, the 10,000-robot runs' window, in
    # interleaved pairs (the machine's speed moves between the table's rows).
    for (mode, loss), by_n in per_robot.items():
        if 1000 in by_n and 10_000 in by_n:
            big = by_n[10_000]
            print(f"{mode} loss={loss:.0%}: CPU cost per robot-step at n = 10,000 is "
                  f"{by_n[1000].cpu[0] / big.cpu[0]:.2f}x that at n = 1000 "
                  f"(their runs above; neighbours at the end {big.neighbours:.1f} and "
                  f"{by_n[1000].neighbours:.1f})")  # fmt: skip
            print_ratios(mode, loss, repeats)


def print_ratios(mode: str, loss: float, pairs: int) -> None:
    """Print `per_robot_ratios`: their median and range."""
    ratios, big_degree, small_degree, (big, small) = per_robot_ratios(mode, loss, pairs)
    seconds = simulated_seconds(Case(mode, 10_000, loss), "fast")
    print(f"{mode} loss={loss:.0%}: over the same {seconds:g} s simulated, "
          f"{statistics.median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f}, "
          f"{pairs} interleaved pairs: {', '.join(f'{r:.2f}' for r in ratios)}; neighbours "
          f"at the end {big_degree:.1f} and {small_degree:.1f}; robot-steps per CPU s "
          f"{big:,.0f} and {small:,.0f})", flush=True)  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10_000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--modes", nargs="+", choices=["lockstep", "events"],
                        default=["lockstep", "events"])  # fmt: skip
    parser.add_argument("--ratios-only", action="store_true",
                        help="only the per-robot cost at n = 10,000 against n = 1000")  # fmt: skip
    args = parser.parse_args()
    if args.ratios_only:
        print(f"load average at the start {os.getloadavg()}")
        for mode, loss in (c for c in CASES if c[0] in args.modes):
            print_ratios(mode, loss, args.repeats)
    else:
        main(args.sizes, args.repeats, tuple(args.modes))
    print(f"load average at the end {os.getloadavg()}")
