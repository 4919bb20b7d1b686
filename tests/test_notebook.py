"""experiments/analysis.ipynb runs top to bottom, headless, on fresh runs of every mode.

The kernel is the `python3` kernel of the interpreter running the tests (ipykernel is
installed beside it), started with ZENFORM_RUN (and ZENFORM_SWEEP) in its environment.
Two runs are made by `zenform launch` (lockstep, and async with random phases) as real
processes over Zenoh.
"""

import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from notebookrun import NOTEBOOK, execute

from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
from zenform.experiments.sweep.grid import read_sweep, run_sweep

ROOT = Path(__file__).resolve().parents[1]
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
LAUNCH_TIMEOUT = 600  # s
_SCRIPT = Path(sys.executable).with_name("zenform")
ZENFORM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "zenform.experiments.cli"]
ASYNC = ["run.mode=async", "run.duration=10", 'clocks.phase="random"']
LOSS_10 = ROOT / "experiments" / "configs" / "faults" / "loss-10.toml"
# A real sweep, small: 2 loss values x 2 variants x 2 seeds of a short run.
SWEEP = f"""\
base = "{LOSS_10}"
seeds = 2

[set]
"run.duration" = 8.0

[grid]
"faults.loss" = [0.0, 0.3]
"agent.variant" = ["paper", "robust"]
"""


def _check(nb: nbformat.NotebookNode, figures_expected: bool = True) -> None:
    code = [c for c in nb.cells if c.cell_type == "code"]
    for cell in code:
        errors = [o for o in cell.outputs if o.output_type == "error"]
        assert not errors, f"{cell.source!r}: {errors}"
    figure_cells = [c for c in code if "figure" in c.metadata.get("tags", [])]
    assert len(figure_cells) >= 5
    for cell in figure_cells:
        images = [o for o in cell.outputs if "image/png" in o.get("data", {})]
        assert images, f"no image from {cell.source!r}"


def _sweep_cell(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    (cell,) = [c for c in nb.cells if "sweep" in c.metadata.get("tags", [])]
    return cell


@pytest.fixture(scope="module")
def fig2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fig2") / "run"
    run_sim(load_config(FIG2), out)
    return out


def test_the_committed_notebook_has_no_outputs() -> None:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None


def test_the_notebook_runs_on_a_sim_run(fig2: Path, tmp_path: Path) -> None:
    nb = execute(fig2, tmp_path)
    _check(nb)
    setup = next(c for c in nb.cells if "setup" in c.metadata.get("tags", []))
    overview = "".join(o["data"].get("text/markdown", "") for o in setup.outputs)
    assert "6, 6, 2" in overview and "the log is complete" in overview
    sweep = _sweep_cell(nb)
    assert "no sweep" in "".join(o.get("text", "") for o in sweep.outputs)


def test_the_notebook_runs_on_a_faulty_async_launch_and_a_sweep(tmp_path: Path) -> None:
    run_dir = tmp_path / "async"
    faults = ["faults.loss=0.2", "faults.delay=0.02", "faults.jitter=0.01", "run.duration=10"]
    sets = [arg for o in faults for arg in ("--set", o)]
    done = subprocess.run(
        [*ZENFORM, "launch", str(LOSS_10), "--out", str(run_dir), "--quiet", *sets],
        capture_output=True,
        text=True,
        timeout=LAUNCH_TIMEOUT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(SWEEP)
    sweep_dir = tmp_path / "sweep"
    run_sweep(read_sweep(sweep_file), sweep_dir, workers=2, quiet=True)
    nb = execute(run_dir, tmp_path, sweep_dir)
    _check(nb)
    sweep = _sweep_cell(nb)
    assert any("image/png" in o.get("data", {}) for o in sweep.outputs)


@pytest.mark.parametrize(
    "mode, overrides",
    [("lockstep", ["run.duration=20"]), ("async", ASYNC)],
    ids=["lockstep", "async"],
)
def test_the_notebook_runs_on_a_launch_run(mode: str, overrides: list[str], tmp_path: Path) -> None:
    out = tmp_path / mode
    sets = [arg for o in overrides for arg in ("--set", o)]
    done = subprocess.run(
        [*ZENFORM, "launch", str(FIG2), "--out", str(out), "--quiet", *sets],
        capture_output=True,
        text=True,
        timeout=LAUNCH_TIMEOUT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    nb = execute(out, tmp_path)
    _check(nb)
