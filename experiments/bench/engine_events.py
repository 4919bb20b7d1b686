"""Event simulator engines side by side: robot-steps per second, fast against reference.

What it measures: the event simulator (`run.mode = "async"`) of
`experiments/configs/faults/base-n30.toml`, both variants, at constant density (30
robots on 9 m x 9 m, 0.37 robots/m^2: the area grows with n), without faults and with
20 % loss, for `--seconds` of simulated time, once per engine, each case in a fresh
process (so that its peak RSS is its own). One robot-step is one sample of one robot:
its neighbour table, the law, its broadcast through the channel to every robot in
range, and its tick.

Figures per case: robot-steps per second of wall time and of the process's CPU time
(the machine is shared: CPU time is what the engine costs, wall time what it took),
the warm-up (importing and loading or compiling the kernels, and a first tiny run: a
user pays it once per process), and the peak RSS. The formation metric
(`world.formation.fit_lattice`, an optimal assignment, O(n^3)) is not the engine's
work: its time is printed apart and taken out of the rates, and at n >= 5000 it is not
run at all (`--metric-below`), so the run measures the engine only.

Run: `.venv/bin/python experiments/bench/engine_events.py [--sizes 100 1000 10000]
[--variants paper robust] [--seconds S] [--reference-below N]` (the reference is not
run at n >= 5000 by default: at ~8,000 robot-steps/s it would take hours). A
benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

BASE = Path(__file__).resolve().parents[1] / "configs" / "faults" / "base-n30.toml"
DENSITY = 30 / 81.0  # robots per m^2 of base-n30
ENGINES = ("reference", "fast")


def _config(n: int, loss: float, seconds: float, variant: str) -> Any:
    from experiments.config import load_config

    side = math.sqrt(n / DENSITY)
    return load_config(
        BASE,
        [
            f"swarm.n={n}",
            f"swarm.K0=[{max(1, round(math.sqrt(n)))},{max(1, round(math.sqrt(n)))}]",
            f"swarm.area=[{side:.6f},{side:.6f}]",
            f"faults.loss={loss}",
            "run.stop_when_formed=false",
            f"run.duration={seconds}",
            f"run.metric_period={seconds}",
            f'agent.variant="{variant}"',
        ],
    )


def _simulator(engine: str, config: Any) -> Any:
    from experiments.scenario import channel_of, clocks_of, outages_of, variant_of
    from experiments.simulate import FINAL_TOLERANCE, initial_conditions, law_params
    from world.eventsim import EventSettings, EventSimulator
    from world.fastevents import FastEventSimulator

    params = law_params(config)
    settings = EventSettings(
        law=params,
        r=config.params.r,
        initial=initial_conditions(config),
        clocks=clocks_of(config),
        duration=config.run.duration,
        metric_period=config.run.metric_period,
        stop_when_formed=False,
        final_tolerance=FINAL_TOLERANCE * min(params.s1, params.s2),
        variant=variant_of(config),
        outages=outages_of(config),
        stride=max(1, int(config.run.duration / params.T)),
    )
    engine_class = FastEventSimulator if engine == "fast" else EventSimulator
    return engine_class(settings, channel_of(config), None)


def case(
    engine: str, variant: str, n: int, loss: float, seconds: float, metric: bool
) -> dict[str, Any]:
    """One run of one engine in this process; its figures."""
    started = time.perf_counter()
    _simulator(engine, _config(4, loss, 1.0, variant)).run()  # imports, kernels, a tiny run
    warm_up = time.perf_counter() - started
    sim = _simulator(engine, _config(n, loss, seconds, variant))
    measure, measuring = sim.tracker.measure_K, [0.0, 0.0]

    def timed_measure(*args: Any) -> Any:
        wall, cpu = time.perf_counter(), time.process_time()
        fit = measure(*args) if metric else None
        measuring[0] += time.perf_counter() - wall
        measuring[1] += time.process_time() - cpu
        return fit

    sim.tracker.measure_K = timed_measure
    wall, cpu = time.perf_counter(), time.process_time()
    result = sim.run()
    wall, cpu = time.perf_counter() - wall - measuring[0], time.process_time() - cpu - measuring[1]
    steps = n * result.t / sim.s.law.T
    return {
        "engine": engine,
        "n": n,
        "loss": loss,
        "simulated_s": result.t,
        "robot_steps": steps,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_wall_s": steps / wall,
        "steps_per_cpu_s": steps / cpu,
        "metric_s": measuring[0] if metric else None,
        "warm_up_s": warm_up,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _in_child(
    engine: str, variant: str, n: int, loss: float, seconds: float, metric: bool
) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--case", engine, variant, str(n), str(loss), str(seconds)]
    if not metric:
        cmd.append("--no-metric")
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"case {cmd[3:]} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(
    sizes: list[int], variants: list[str], seconds: float, reference_below: int, metric_below: int
) -> None:
    """Run every case, each in its own process, and print the table."""
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"event simulator engines: base-n30 scaled to n, {seconds:g} s simulated")
    print(f"load average before: {' '.join(load)}")
    print(
        f"{'variant':>7} {'n':>6} {'loss':>5} {'engine':>9} {'steps/s wall':>13} "
        f"{'steps/s cpu':>12} {'warm-up s':>9} {'metric s':>9} {'peak MB':>8} {'speed-up':>9}"
    )
    for variant, n, loss in itertools.product(variants, sizes, (0.0, 0.2)):
        rows = {}
        for engine in ENGINES:
            if engine == "reference" and n >= reference_below:
                continue
            rows[engine] = row = _in_child(engine, variant, n, loss, seconds, n < metric_below)
            gain = ""
            if engine == "fast" and "reference" in rows:
                ratio = row["steps_per_cpu_s"] / rows["reference"]["steps_per_cpu_s"]
                gain = f"{ratio:.1f}x"
            metric = "-" if row["metric_s"] is None else f"{row['metric_s']:.2f}"
            print(
                f"{variant:>7} {n:>6} {loss:>5.2f} {engine:>9} {row['steps_per_wall_s']:>13,.0f} "
                f"{row['steps_per_cpu_s']:>12,.0f} {row['warm_up_s']:>9.2f} {metric:>9} "
                f"{row['peak_rss_mb']:>8.0f} {gain:>9}",
                flush=True,
            )
    with open("/proc/loadavg") as f:
        print(f"load average after: {' '.join(f.read().split()[:3])}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--variants", nargs="+", default=["paper", "robust"])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--reference-below", type=int, default=5000)
    parser.add_argument("--metric-below", type=int, default=5000)
    parser.add_argument("--case", nargs=5, metavar=("ENGINE", "VARIANT", "N", "LOSS", "SECONDS"))
    parser.add_argument("--no-metric", action="store_true")
    args = parser.parse_args()
    if args.case:
        engine, variant, n, loss, seconds = args.case
        figures = case(engine, variant, int(n), float(loss), float(seconds), not args.no_metric)
        print(json.dumps(figures))
    else:
        main(args.sizes, args.variants, args.seconds, args.reference_below, args.metric_below)
