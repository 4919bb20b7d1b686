"""The analysis notebook executed headless on a run directory (tests of the notebook)."""

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "experiments" / "analysis.ipynb"
CELL_TIMEOUT = 120  # s per cell; a guard, not a wait


def execute(run_dir: Path, cwd: Path, sweep_dir: Path | None = None) -> nbformat.NotebookNode:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    env = {"ZENFORM_RUN": str(run_dir)}
    if sweep_dir is not None:
        env["ZENFORM_SWEEP"] = str(sweep_dir)
    saved = {key: os.environ.get(key) for key in ("ZENFORM_RUN", "ZENFORM_SWEEP")}
    os.environ.pop("ZENFORM_SWEEP", None)
    os.environ.update(env)  # the kernel inherits the environment when it starts
    try:
        client = NotebookClient(
            nb,
            kernel_name="python3",
            timeout=CELL_TIMEOUT,
            resources={"metadata": {"path": str(cwd)}},
        )
        client.execute()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return nb
