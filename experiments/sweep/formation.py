"""Sweep of random fault-free cases: does the law form from almost every start?

Each case draws n in 2..40, a consensus K̄ (through K0: constant, or a range whose
floor-average consensus lands inside it), s1 and s2 (equal or not), r between 1.5 and
5 times max(s1, s2) and a start area that makes stage one real work, then runs the
synchronous simulator. The rate counts only the cases whose r-disk graph stayed
connected throughout (the paper's Assumption 2.1, which its law does not guarantee);
each failure is printed with its case index, seed and cause.

    python -m zenform.experiments.sweep.formation --cases 200            # the issue's sweep
    python -m zenform.experiments.sweep.formation --case 17 --out runs/c17  # rerun one case
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zenform.experiments.run.config import Config, apply_overrides, config_from_dict
from zenform.experiments.run.simulate import run_sim
from zenform.world import seeds

SWEEP_SEED = 20261213
DURATION = 900.0  # s of simulated time a case may take at most


@dataclass(frozen=True)
class CaseResult:
    """The outcome of one case, small enough to send between processes."""

    index: int
    seed: int
    n: int
    K: int | None
    rows: tuple[int, ...]
    formed: bool
    connected: bool
    disconnected_at: float | None
    time_to_form: float | None
    error: float
    stages: str
    params: str
    wall: float

    @property
    def cause(self) -> str:
        """Why the case did not form ("" if it did)."""
        if self.formed:
            return ""
        if not self.connected:
            return f"connectivity lost at t = {self.disconnected_at:.1f} s"
        return (
            f"not formed: rows {list(self.rows)}, K̄ {self.K}, error {self.error:.3f}, {self.stages}"
        )


def case_config(
    index: int, sweep_seed: int = SWEEP_SEED, overrides: Sequence[str] = ()
) -> Config:
    """The config of case `index`: parameters drawn from the sweep's own stream.

    `overrides` are `--set KEY=VALUE` texts applied on top (e.g. a reading of the law).
    """
    rng = seeds.stream(sweep_seed, seeds.SWEEP_CASES, index)
    n = int(rng.integers(2, 41))
    K = int(rng.integers(1, n + 1))
    if rng.random() < 0.5:
        K0 = [K, K]
    else:  # a range: the floor-average consensus lands somewhere inside it
        lo = int(rng.integers(1, K + 1))
        K0 = [lo, int(rng.integers(K, n + 1))]
    s1 = float(rng.uniform(0.5, 2.0))
    s2 = s1 if rng.random() < 0.3 else float(s1 * rng.uniform(0.5, 2.0))
    r = float(rng.uniform(1.5, 5.0) * max(s1, s2))
    side = float(math.sqrt(n) * r * rng.uniform(0.25, 0.6))  # mean degree ~9-50, capped by n-1
    data = {
        "name": f"sweep-{index}",
        "seed": int(rng.integers(0, 2**31)),
        "swarm": {"n": n, "K0": K0, "area": [side, side]},
        "params": {"s1": s1, "s2": s2, "r": r, "T": 0.1, "v0": 0.2, "vmax": 2.0 * max(s1, s2)},
        "run": {"duration": DURATION, "stop_when_formed": True, "metric_period": 1.0},
    }
    source = f"sweep case {index}"
    return config_from_dict(apply_overrides(data, overrides, source), source=source)


def run_case(
    index: int,
    sweep_seed: int = SWEEP_SEED,
    out: Path | None = None,
    overrides: Sequence[str] = (),
) -> CaseResult:
    """Run one case (in a worker process) and boil its summary down."""
    config = case_config(index, sweep_seed, overrides)
    start = time.perf_counter()
    s = run_sim(config, out)
    p = config.params
    stages = "stage two reached" if s["stage_two_at"] is not None else "stage two never reached"
    return CaseResult(
        index=index,
        seed=config.seed,
        n=config.swarm.n,
        K=s["K"],
        rows=tuple(s["rows"]),
        formed=s["formed"],
        connected=s["connected"],
        disconnected_at=s["disconnected_at"],
        time_to_form=s["time_to_form"],
        error=s["formation_error"],
        stages=stages,
        params=f"n={config.swarm.n} K0={list(config.swarm.K0)} s1={p.s1:.2f} s2={p.s2:.2f} "
        f"r={p.r:.2f} area={config.swarm.area[0]:.1f}",
        wall=time.perf_counter() - start,
    )


def sweep(
    cases: Sequence[int],
    jobs: int,
    sweep_seed: int = SWEEP_SEED,
    overrides: Sequence[str] = (),
) -> list[CaseResult]:
    """Run the cases in `jobs` spawned worker processes, printing each as it ends."""
    results: list[CaseResult] = []
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        futures = [pool.submit(run_case, i, sweep_seed, None, tuple(overrides)) for i in cases]
        for done, future in enumerate(cf.as_completed(futures), start=1):
            res = future.result()
            results.append(res)
            mark = "formed" if res.formed else ("DISCONNECTED" if not res.connected else "FAILED")
            ttf = f"{res.time_to_form:7.1f} s" if res.time_to_form is not None else "      -  "
            print(
                f"[{done:4d}/{len(futures)}] case {res.index:4d} {mark:12s} rows "
                f"{'-'.join(map(str, res.rows)):14s} t_form {ttf} ({res.params}; "
                f"{res.wall:.1f} s wall)",
                flush=True,
            )
    return sorted(results, key=lambda r: r.index)


def report(results: Sequence[CaseResult]) -> dict[str, Any]:
    """Print and return the success rate over the cases that stayed connected.

    Also prints the share that lost connectivity and every failure with its seed and cause.
    """
    connected = [r for r in results if r.connected]
    formed = [r for r in connected if r.formed]
    lost = [r for r in results if not r.connected]
    failures = [r for r in results if not r.formed]
    rate = len(formed) / len(connected) if connected else float("nan")
    print()
    print(
        f"cases: {len(results)}; stayed connected: {len(connected)}; "
        f"lost connectivity: {len(lost)} ({len(lost) / len(results):.1%})"
    )
    print(f"formed among connected cases: {len(formed)}/{len(connected)} = {rate:.1%}")
    formed_all = [r for r in results if r.formed]
    print(f"formed among all cases: {len(formed_all)}/{len(results)}")
    if formed:
        times = sorted(r.time_to_form for r in formed if r.time_to_form is not None)
        print(
            f"time to form (connected, formed): median {times[len(times) // 2]:.1f} s, "
            f"max {times[-1]:.1f} s"
        )
    for r in failures:
        print(f"  failure: case {r.index} seed {r.seed} ({r.params}): {r.cause}")
    other = [r for r in failures if r.connected]
    print(f"failures other than lost connectivity: {len(other)}")
    return {
        "rate": rate,
        "connected": len(connected),
        "lost": len(lost),
        "other_failures": len(other),
    }


def main(
    cases: int,
    first: int,
    jobs: int,
    sweep_seed: int,
    overrides: Sequence[str] = (),
    json_path: Path | None = None,
) -> int:
    """Run cases first..first+cases-1; exit 1 if the rate over connected cases is < 99%.

    With `json_path`, every case's result is written there too (a list of objects).
    """
    results = sweep(range(first, first + cases), jobs, sweep_seed, overrides)
    if json_path is not None:
        rows = [dataclasses.asdict(r) | {"cause": r.cause} for r in results]
        json_path.write_text(json.dumps({"overrides": list(overrides), "cases": rows}) + "\n")
    figures = report(results)
    return 0 if figures["rate"] >= 0.99 else 1


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=200, help="number of cases (default 200)")
    parser.add_argument("--first", type=int, default=0, help="index of the first case")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    parser.add_argument("--seed", type=int, default=SWEEP_SEED, help="the sweep's seed")
    parser.add_argument("--case", type=int, help="run only this case, in this process")
    parser.add_argument("--out", type=Path, help="with --case: write its run directory here")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="a config override for every case, e.g. agent.anchor=first",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, help="write every case's result here too")
    return parser.parse_args(argv)


if __name__ == "__main__":
    args = _parse(None)
    if args.case is not None:
        res = run_case(args.case, args.seed, args.out, args.overrides)
        print(res.params, "->", "formed" if res.formed else res.cause)
        sys.exit(0 if res.formed else 1)
    sys.exit(main(args.cases, args.first, args.jobs, args.seed, args.overrides, args.json))
