"""experiments.analysis.scaling on sweep directories written here: tables, fits, figures."""

import json
import math
from pathlib import Path

import pytest

from zenform.experiments.analysis.scaling import (
    analyse,
    cell_table,
    censored_cells,
    main,
    plot_phases,
)
from zenform.experiments.sweep.grid import (
    DEFINITION_NAME,
    RESULTS_NAME,
    build_config,
    expand_cells,
    read_sweep,
    validate_sweep,
)

ROOT = Path(__file__).resolve().parents[1]
GRID_KEY = "swarm.n+run.duration+run.metric_period"


def write_sweep_dir(out: Path, rows_by_n: dict[int, list[dict]], cap: float = 1e6) -> Path:
    """A scale sweep's directory: its definition and one results row per run given."""
    out.mkdir(parents=True)
    definition = {
        "base_config": {"swarm": {"n": 30}, "agent": {"variant": "paper"}},
        "set": [["agent.variant", "paper"]],
        "grid": [[GRID_KEY, [[n, cap, 1.0] for n in rows_by_n]]],
    }
    (out / DEFINITION_NAME).write_text(json.dumps({"name": "s", "definition": definition}))
    with open(out / RESULTS_NAME, "w") as stream:
        for n, rows in rows_by_n.items():
            for seed, row in enumerate(rows):
                full = {"cell": f"{GRID_KEY}=[{n}]", "values": {GRID_KEY: [n, cap, 1.0]},
                        "seed": seed, "connected": True, "error": None, **row}  # fmt: skip
                stream.write(json.dumps(full) + "\n")
    return out


def formed(t: float) -> dict:
    """A formed run whose phases are the fifths of its time to form."""
    marks = {"agreed_at": t / 5, "aligned_at": 2 * t / 5, "counted_at": 3 * t / 5,
             "stage_two_at": 4 * t / 5}  # fmt: skip
    return {"formed": True, "time_to_form": t, "stop_reason": "formed", **marks}


CAPPED = {"formed": False, "time_to_form": None, "stop_reason": "duration", "agreed_at": 1.0,
          "aligned_at": None, "counted_at": None, "stage_two_at": None}  # fmt: skip


def test_an_exact_square_law_fits_exponent_two_and_a_mostly_capped_cell_is_left_out(tmp_path):
    rows = {n: [formed(0.5 * n**2 * (1 + 0.01 * s)) for s in range(5)] for n in (10, 20, 40)}
    rows[80] = [formed(0.5 * 80**2), CAPPED, CAPPED]  # median: not formed
    curves, fits = analyse([write_sweep_dir(tmp_path / "s", rows)], resamples=200)
    fit = fits["s"]["time to form"]
    assert fit.ns == (10, 20, 40)
    assert math.isclose(fit.exponent, 2.0, abs_tol=1e-9)
    assert 1.9 < fit.lo <= fit.exponent <= fit.hi < 2.1
    assert math.isclose(fits["s"]["line"].exponent, 2.0, abs_tol=1e-9)
    table = cell_table(curves)
    assert "| 80 | 3 | 1/3 [0.06, 0.79] | 0 (0) | 2 (1,000,000) | 3,200 (3,200–3,200," in table


def test_min_n_fits_from_that_n_on(tmp_path):
    rows = {10: [formed(1000.0)], **{n: [formed(0.5 * n**2)] for n in (20, 40, 80)}}
    curves, fits = analyse([write_sweep_dir(tmp_path / "s", rows)], resamples=20, min_n=20)
    assert sorted(curves["s"]) == [20, 40, 80]
    assert math.isclose(fits["s"]["time to form"].exponent, 2.0, abs_tol=1e-9)


def test_a_sweep_of_one_cell_joins_its_curve(tmp_path):
    small = {n: [formed(0.5 * n**2)] for n in (10, 20)}
    _, fits = analyse(
        [write_sweep_dir(tmp_path / "s", small),
         write_sweep_dir(tmp_path / "s-n40", {40: [formed(0.5 * 40**2)]})],
        resamples=20,
    )  # fmt: skip
    assert set(fits) == {"s"}
    assert fits["s"]["time to form"].ns == (10, 20, 40)


def test_more_seeds_of_one_cell_join_its_curve_and_its_cell(tmp_path):
    curves, _ = analyse(
        [write_sweep_dir(tmp_path / "s", {n: [formed(0.5 * n**2)] for n in (10, 20)}),
         write_sweep_dir(tmp_path / "s-n40", {40: [formed(800.0)]}),
         write_sweep_dir(tmp_path / "s-n40-s1", {40: [formed(810.0), CAPPED]})],
        resamples=20,
    )  # fmt: skip
    assert set(curves) == {"s"}
    assert len(curves["s"][40]) == 3


def test_each_cell_shows_its_cap_and_a_cell_joined_from_another_file_its_own(tmp_path):
    curves, _ = analyse(
        [write_sweep_dir(tmp_path / "s", {10: [formed(50.0), CAPPED]}, cap=300.0),
         write_sweep_dir(tmp_path / "a" / "s-n20", {20: [CAPPED, CAPPED]}, cap=7000.0),
         write_sweep_dir(tmp_path / "b" / "s-n20", {20: [formed(200.0)]}, cap=400.0)],
        resamples=20,
    )  # fmt: skip
    assert {n: sorted({r.cap for r in runs}) for n, runs in curves["s"].items()} == {
        10: [300.0],
        20: [400.0, 7000.0],
    }
    table = cell_table(curves)
    assert "| 10 | 2 | 1/2 [0.09, 0.91] | 0 (0) | 1 (300) |" in table
    assert "| 20 | 3 | 1/3 [0.06, 0.79] | 0 (0) | 2 (7,000 / 400) |" in table


def test_the_cells_mostly_not_formed_are_the_censored_ones_drawn_at_their_cap(tmp_path):
    rows = {10: [formed(50.0), formed(60.0), CAPPED], 20: [formed(90.0), CAPPED],
            40: [CAPPED, CAPPED]}  # fmt: skip
    directory = write_sweep_dir(tmp_path / "s", rows, cap=500.0)
    curves, _ = analyse([directory], resamples=10)
    assert censored_cells(curves["s"]) == [(20, 500.0), (40, 500.0)]
    figures = tmp_path / "fig"
    assert main([str(directory), "--figures", str(figures), "--boot", "10"]) == 0
    assert (figures / "scaling-time.png").read_bytes().startswith(b"\x89PNG")


def test_the_phase_figure_leaves_out_a_curve_censored_in_every_cell(tmp_path, monkeypatch):
    drawn = []
    monkeypatch.setattr(
        "zenform.experiments.analysis.scaling.curve_name", lambda c, rs: drawn.append(c) or c
    )
    curves, _ = analyse(
        [write_sweep_dir(tmp_path / "s", {14: [formed(10.0)], 30: [formed(40.0)]}),
         write_sweep_dir(tmp_path / "t", {200: [CAPPED]})],
        resamples=10,
    )  # fmt: skip
    plot_phases(curves, tmp_path / "phases.png")
    assert drawn == ["s"]
    assert (tmp_path / "phases.png").read_bytes().startswith(b"\x89PNG")


def test_the_command_writes_tables_and_both_figures(tmp_path):
    rows = {n: [formed(float(n)), formed(float(n) + 1)] for n in (14, 30)}
    directory = write_sweep_dir(tmp_path / "s", rows)
    md, figures = tmp_path / "t.md", tmp_path / "fig"
    assert main([str(directory), "--md", str(md), "--figures", str(figures), "--boot", "50"]) == 0
    assert "Fitted exponents" in md.read_text()
    for name in ("scaling-time.png", "scaling-phases.png"):
        assert (figures / name).read_bytes().startswith(b"\x89PNG")


def test_the_scale_sweeps_keep_the_density_of_base_n30_at_every_n():
    files = sorted((ROOT / "experiments" / "sweeps").glob("scale-*.toml"))
    ns = set()
    for path in files:
        sweep = read_sweep(path)
        base = validate_sweep(sweep, expand_cells(sweep))
        for cell in expand_cells(sweep):
            config = build_config(sweep, base, cell, sweep.first_seed)
            width, height = config.swarm.area
            assert width == height
            assert config.swarm.n / (width * height) == pytest.approx(30 / 81)
            assert config.run.duration > 10 * config.swarm.n  # the cap grows with n
            ns.add(config.swarm.n)
    assert ns == {14, 30, 50, 100, 200, 500, 1000}
