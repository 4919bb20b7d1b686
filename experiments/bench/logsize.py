"""Run-log size at n = 1000: a whole 2,000-s run with the default log, and its report.

What it measures: `zenform sim experiments/configs/paper_fig3_fixedK.toml` at n = 1000
in a 50 m x 50 m box (0.4 robots/m², a connected start, every K_i(0) = 10), stop_when_formed
off, in lockstep and in event mode (`run.mode = "async"`), for `--target` s simulated on
the fast engine with the default log (`run.log = "budget"`, 200 MB). It prints the log's
bytes by record kind, the policy's factors and its own estimate (which assumes a square
lattice's degree throughout, an upper estimate), and the wall time of `zenform report`
on the run (every figure, the GIF, report.md) and of loading it for the notebook
(`experiments.analysis.runs.load_run`), and of the analysis notebook run top to bottom on
it, headless (nbclient, as tests/test_notebook.py runs it).

Run: `.venv/bin/python experiments/bench/logsize.py [--target S]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import collections
import os
import tempfile
import time
from pathlib import Path

import msgpack
import nbformat
from nbclient import NotebookClient

from zenform.experiments.analysis.report import write_report
from zenform.experiments.analysis.runs import load_run
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import initial_conditions, log_estimate, log_policy, run_sim
from zenform.world.runlog import LOG_NAME, read_log

# the fixed-K figure: paper_fig3.toml's K_i(0) are 15 explicit values, for n = 15 only
FIG3 = Path(__file__).resolve().parents[1] / "configs" / "paper_fig3_fixedK.toml"
NOTEBOOK = Path(__file__).resolve().parents[1] / "analysis.ipynb"
SWARM = ["swarm.n=1000", "swarm.area=[50.0,50.0]", "run.stop_when_formed=false"]
MB = 1e6  # bytes


def _sizes(log: Path) -> collections.Counter[str]:
    """Bytes of the log by record kind."""
    sizes: collections.Counter[str] = collections.Counter()
    for record in read_log(log).records:
        sizes[str(record.get("kind"))] += len(msgpack.packb(record, use_bin_type=True))
    return sizes


def _notebook(run: Path) -> float:
    """Wall seconds of experiments/analysis.ipynb run headless on `run` (kernel start too)."""
    nb = nbformat.read(NOTEBOOK, as_version=4)  # type: ignore[no-untyped-call]
    saved = os.environ.get("ZENFORM_RUN")
    os.environ["ZENFORM_RUN"] = str(run)  # the kernel inherits it when it starts
    started = time.perf_counter()
    try:
        client = NotebookClient(
            nb, kernel_name="python3", resources={"metadata": {"path": str(run)}}
        )
        client.execute()
    finally:
        if saved is None:
            os.environ.pop("ZENFORM_RUN")
        else:
            os.environ["ZENFORM_RUN"] = saved
    return time.perf_counter() - started


def measure(mode: str, target: float) -> None:
    """Run one mode for `target` s with the default log; print its size and report time."""
    config = load_config(FIG3, [*SWARM, f'run.mode="{mode}"', f"run.duration={target}"])
    ic = initial_conditions(config)
    policy, estimate = log_policy(config, ic), log_estimate(config, ic)
    print(
        f"\n{mode}: n = 1000, {target:g} s, default policy: poses/variables every "
        f"{policy.state_every} periods, decisions/timing every {policy.decisions_every}; "
        f"its own estimate (a square lattice's degree throughout): full log "
        f"{(estimate.state_bytes + estimate.decision_bytes) / MB:.0f} MB, default log "
        f"{estimate.decimated(policy) / MB:.0f} MB",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        started = time.perf_counter()
        summary = run_sim(config, out)
        wall = time.perf_counter() - started
        size = (out / LOG_NAME).stat().st_size
        sizes = _sizes(out / LOG_NAME)
        started = time.perf_counter()
        load_run(out)
        loading = time.perf_counter() - started
        started = time.perf_counter()
        write_report(out, say=lambda _: None)
        report = time.perf_counter() - started
        notebook = _notebook(out)
    kinds = ", ".join(f"{k} {v / MB:.1f}" for k, v in sorted(sizes.items(), key=lambda kv: -kv[1]))
    print(
        f"  measured: {float(summary['final_time']):g} s simulated in {wall:.0f} s wall; "
        f"log {size / MB:.1f} MB ({kinds} MB by kind)\n"
        f"  load_run {loading:.1f} s, zenform report {report:.1f} s, the analysis notebook "
        f"top to bottom {notebook:.1f} s",
        flush=True,
    )


def main() -> None:
    """Parse the arguments and measure both modes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", type=float, default=2000.0, help="simulated s to run")
    args = parser.parse_args()
    for mode in ("lockstep", "async"):
        measure(mode, args.target)


if __name__ == "__main__":
    main()
