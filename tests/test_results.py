"""The committed sweep results (experiments/results/) are those of the sweep files named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from zenform.experiments.sweep.grid import (
    DEFINITION_NAME,
    RESULTS_NAME,
    expand_cells,
    read_results,
    read_sweep,
    sweep_definition,
    validate_sweep,
)

ROOT = Path(__file__).resolve().parents[1] / "experiments"
RESULTS = sorted(p for p in (ROOT / "results").iterdir() if p.is_dir())


def test_there_are_results_to_check() -> None:
    assert RESULTS


@pytest.mark.parametrize("out", RESULTS, ids=[p.name for p in RESULTS])
def test_results_hold_their_sweep_files_definition_and_its_cells_and_seeds(out: Path) -> None:
    sweep = read_sweep(ROOT / "sweeps" / f"{out.name}.toml")
    cells = expand_cells(sweep)
    stored = json.loads((out / DEFINITION_NAME).read_text(encoding="utf-8"))["definition"]
    assert json.dumps(stored, sort_keys=True) == json.dumps(
        sweep_definition(sweep, validate_sweep(sweep, cells)), sort_keys=True
    )
    rows = read_results(out / RESULTS_NAME)
    seeds = range(sweep.first_seed, sweep.first_seed + sweep.seed_count)
    pairs = [(row["cell"], row["seed"]) for row in rows]
    assert rows and len(set(pairs)) == len(pairs)  # no run counted twice
    assert {cell for cell, _ in pairs} <= {cell.id for cell in cells}
    assert all(seed in seeds for _, seed in pairs)
    assert all(row["error"] is None for row in rows)
