"""Run-log size at n = 1000: MB per simulated second, and a 2,000-s run extrapolated.

What it measures: `zenform sim experiments/configs/paper_fig3.toml` at n = 1000 in a
50 m x 50 m box (0.4 robots/m², a connected start), stop_when_formed off, in lockstep
and in event mode (`run.mode = "async"`), with the default log (`run.log = "budget"`,
200 MB) as it is chosen for a run of `--target` s: that policy is computed for the
target duration. The short run of `--seconds` s is logged in full; its bytes by record
kind over the simulated seconds give each kind's MB/s, the default log keeps 1 in m of a
kind's records (m its policy factor), and the rate times the target duration (plus the
run's fixed records) gives the size of the full-length run.

That figure is an extrapolation from the first `--seconds` s, not a measurement of a
2,000-s run (the reference engine would take hours). The first seconds are stage one
in a random start; a formed lattice has more neighbours in range per robot, hence more
delivery decisions per period: the script also prints the policy's own estimate, which
assumes the square lattice's degree for the whole run (an upper estimate).

Run: `.venv/bin/python experiments/bench/logsize.py [--seconds S] [--target S]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path

import msgpack

from experiments.config import load_config
from experiments.simulate import initial_conditions, log_estimate, log_policy, run_sim
from world.runlog import DECISION_KINDS, LOG_NAME, STATE_KINDS, LogPolicy, read_log

FIG3 = Path(__file__).resolve().parents[1] / "configs" / "paper_fig3.toml"
SWARM = ["swarm.n=1000", "swarm.area=[50.0,50.0]", "run.stop_when_formed=false"]
MB = 1e6  # bytes
FIXED_KINDS = ("run", "end")  # written once a run, whatever its length


def _sizes(log: Path) -> collections.Counter[str]:
    """Bytes of the log by record kind."""
    sizes: collections.Counter[str] = collections.Counter()
    for record in read_log(log).records:
        sizes[str(record.get("kind"))] += len(msgpack.packb(record, use_bin_type=True))
    return sizes


def _factor(policy: LogPolicy, kind: str) -> int:
    """The share (1 in m) of a kind's records the policy keeps."""
    if kind in STATE_KINDS:
        return policy.state_every
    return policy.decisions_every if kind in DECISION_KINDS else 1


def measure(mode: str, seconds: float, target: float) -> None:
    """Log one mode fully for `seconds`; print the MB/s of the full and the default log."""
    sets = [*SWARM, f'run.mode="{mode}"']
    planned = load_config(FIG3, [*sets, f"run.duration={target}"])
    ic = initial_conditions(planned)
    policy, estimate = log_policy(planned, ic), log_estimate(planned, ic)
    print(
        f"\n{mode}: n = 1000, default policy for a {target:g}-s run: poses/variables "
        f"every {policy.state_every} periods, decisions/timing every "
        f"{policy.decisions_every}; its own estimate (a square lattice's degree "
        f"throughout): full log {(estimate.state_bytes + estimate.decision_bytes) / MB:.0f} "
        f"MB, default log {estimate.decimated(policy) / MB:.0f} MB"
    )
    config = load_config(FIG3, [*sets, f"run.duration={seconds}", 'run.log="full"'])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        started = time.perf_counter()
        summary = run_sim(config, out)
        wall = time.perf_counter() - started
        sizes = _sizes(out / LOG_NAME)
    simulated = float(summary["final_time"])
    periodic = {k: v / simulated / MB for k, v in sizes.items() if k not in FIXED_KINDS}
    fixed = sum(sizes[k] for k in FIXED_KINDS) / MB
    kinds = ", ".join(f"{k} {v:.3f}" for k, v in sorted(periodic.items(), key=lambda kv: -kv[1]))
    full_rate = sum(periodic.values())
    default_rate = sum(v / _factor(policy, k) for k, v in periodic.items())
    print(
        f"  measured: full log of {simulated:g} s simulated ({wall:.0f} s wall): "
        f"{full_rate:.3f} MB per simulated s ({kinds})"
    )
    print(
        f"  default log: {default_rate:.4f} MB per simulated s (each kind's rate over its "
        f"factor)\n  extrapolated to {target:g} s: full log {fixed + full_rate * target:.0f} MB, "
        f"default log {fixed + default_rate * target:.0f} MB"
    )


def main() -> None:
    """Parse the arguments and measure both modes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated s to run")
    parser.add_argument("--target", type=float, default=2000.0, help="run length to plan for")
    args = parser.parse_args()
    for mode in ("lockstep", "async"):
        measure(mode, args.seconds, args.target)


if __name__ == "__main__":
    main()
