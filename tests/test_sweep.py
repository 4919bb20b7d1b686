"""`zenform sweep`: the sweep file, the tables, the plots, resuming and Ctrl-C, run for real.

Every sweep here is a handful of 4-robot fault-free simulator runs of a few simulated
seconds; the pool of spawned workers is the slow part, so the module runs one sweep and
the resume tests work on copies of its directory.
"""

import contextlib
import csv
import faulthandler
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from zenform.experiments.cli import main
from zenform.experiments.errors import ConfigError, ExperimentError
from zenform.experiments.run.config import parse_override, toml_value
from zenform.experiments.sweep.grid import (
    DEFINITION_NAME,
    RESULTS_NAME,
    _run_order,
    build_config,
    expand_cells,
    parse_sweep,
    read_results,
    read_sweep,
    run_sweep,
    sweep_definition,
)
from zenform.experiments.sweep.outputs import (
    TABLE_CSV_NAME,
    TABLE_MD_NAME,
    aggregate,
    plot_key,
    plot_keys,
    plot_lines,
    results_csv,
    table_csv,
)
from zenform.experiments.sweep.stats import wilson_interval

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DEADLINE = 120  # s; a guard against a hung pool, not a wait
STEP = 0.02  # s between looks at a file another process writes

BASE = """\
name = "tiny"
seed = 0

[swarm]
n = 4
area = [2.0, 2.0]

[params]
r = 3.0

[run]
duration = 30.0
"""

# 2 cells x 2 seeds: 0.5 s is too short to form, 30 s is plenty (they form at ~5 s).
SWEEP = """\
base = "base.toml"
seeds = 2

[set]
"run.metric_period" = 0.5

[grid]
"run.duration" = [0.5, 30.0]
"params.v0" = [0.2]
"""


@contextlib.contextmanager
def deadline(seconds: float = DEADLINE):
    """Kill the test run with every thread's traceback if the block takes too long."""
    faulthandler.dump_traceback_later(seconds, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


@pytest.fixture(autouse=True)
def _deadline():
    with deadline():
        yield


def write_sweep(directory: Path, text: str, name: str = "sweep.toml") -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "base.toml").write_text(BASE)
    path = directory / name
    path.write_text(text)
    return path


def jsonl_lines(out: Path) -> list[str]:
    return (out / RESULTS_NAME).read_text().splitlines()


def csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The module's one real sweep: (sweep, its directory, the rows it ran)."""
    with deadline():
        directory = tmp_path_factory.mktemp("small")
        sweep = read_sweep(write_sweep(directory, SWEEP))
        out = directory / "out"
        rows = run_sweep(sweep, out, workers=2, quiet=True)
    return sweep, out, rows


def copy_of(small, tmp_path: Path) -> Path:
    _, out, _ = small
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    return copy


# --------------------------------------------------------------------------- parsing


def test_parse_an_int_of_seeds_and_the_defaults(tmp_path):
    sweep = read_sweep(write_sweep(tmp_path, SWEEP, "fig.toml"))
    assert sweep.name == "fig"
    assert sweep.base == tmp_path / "base.toml"
    assert sweep.seeds == range(0, 2)
    assert sweep.mode == "sim"
    assert sweep.fixed == (("run.metric_period", 0.5),)
    assert sweep.grid == (("run.duration", (0.5, 30.0)), ("params.v0", (0.2,)))
    assert [c.id for c in expand_cells(sweep)] == [
        "run.duration=0.5,params.v0=0.2",
        "run.duration=30.0,params.v0=0.2",
    ]


def test_parse_first_and_count_of_seeds_name_mode_and_types(tmp_path):
    data = tomllib.loads(
        'name = "loss"\nbase = "../configs/b.toml"\nseeds = [5, 3]\nmode = "launch"\n'
        '[grid]\n"swarm.n" = [4, 5]\n"params.v0" = [1, 1.5]\n"clocks.phase" = ["aligned"]\n'
        '"swarm.K0" = [[1, 4]]\n'
    )
    sweep = parse_sweep(data, tmp_path / "sweeps" / "s.toml", ["run.speed=2"])
    assert sweep.name == "loss"
    assert sweep.base == tmp_path / "configs" / "b.toml"
    assert sweep.seeds == range(5, 8)
    assert sweep.mode == "launch"
    assert sweep.overrides == ("run.speed=2",)
    cells = expand_cells(sweep)
    assert len(cells) == 4
    values = dict(cells[1].values)
    assert type(values["swarm.n"]) is int and type(values["params.v0"]) is float
    assert cells[1].id == "swarm.n=4,params.v0=1.5,clocks.phase=aligned,swarm.K0=[1,4]"


def test_no_grid_is_one_cell(tmp_path):
    sweep = parse_sweep({"base": "b.toml", "seeds": 1}, tmp_path / "s.toml")
    assert [c.id for c in expand_cells(sweep)] == ["base"]


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('base = "base.toml"\nseeds = 2\ngrdi = 1\n', "grdi"),
        ("seeds = 2\n", "base"),
        ('base = "nowhere.toml"\nseeds = 2\n', "base"),
        ('base = "base.toml"\n', "seeds"),
        ('base = "base.toml"\nseeds = 0\n', "seeds"),
        ('base = "base.toml"\nseeds = [3]\n', "seeds"),
        ('base = "base.toml"\nseeds = [-1, 3]\n', "seeds"),
        ('base = "base.toml"\nseeds = true\n', "seeds"),
        ('base = "base.toml"\nseeds = 2\nmode = "async"\n', "mode"),
        ('base = "base.toml"\nseeds = 2\norder = "random"\n', "order"),
        ('base = "base.toml"\nseeds = 2\n[grid]\n"params.v0" = []\n', "[grid] params.v0"),
        ('base = "base.toml"\nseeds = 2\n[grid]\n"params.v0" = 0.2\n', "[grid] params.v0"),
        ('base = "base.toml"\nseeds = 2\n[grid]\n"params.v0" = [1, 1]\n', "[grid] params.v0"),
        ('base = "base.toml"\nseeds = 2\n[grid]\nseed = [1, 2]\n', "[grid] seed"),
        ('base = "base.toml"\nseeds = 2\n[set]\nparams.v0 = 0.3\n', "[set] params"),
        (
            'base = "base.toml"\nseeds = 2\n[set]\n"params.v0" = 0.3\n[grid]\n"params.v0" = [1]\n',
            "[grid] params.v0",
        ),
        ('base = "base.toml"\nseeds = 2\ngrid = 3\n', "grid"),
        ("base = [", "<file>"),
    ],
)
def test_a_bad_sweep_file_names_the_file_and_key(tmp_path, text, key):
    path = write_sweep(tmp_path, text)
    with pytest.raises(ConfigError) as caught:
        read_sweep(path)
    assert caught.value.file == str(path)
    assert caught.value.key == key
    assert str(caught.value).startswith(f"{path}: {key}: ")


def test_an_unknown_config_key_in_the_grid_names_the_sweep_file(tmp_path):
    path = write_sweep(tmp_path, SWEEP.replace('"params.v0"', '"params.vv0"'))
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=r"\[grid\] params\.vv0: unknown key") as caught:
        run_sweep(read_sweep(path), out, workers=2, quiet=True)
    assert caught.value.file == str(path)
    assert not out.exists()


def test_an_invalid_cell_fails_before_any_run_starts(tmp_path):
    path = write_sweep(tmp_path, SWEEP.replace("[0.2]", "[0.2, -1.0]"))
    out = tmp_path / "out"
    with pytest.raises(ExperimentError) as caught:
        run_sweep(read_sweep(path), out, workers=2, quiet=True)
    message = str(caught.value)
    assert message.startswith(f"{path}: cell run.duration=0.5,params.v0=-1.0, seed 0: ")
    assert "params.v0: expected finite float >= 0, got -1.0" in message
    assert not out.exists()  # nothing was written, no pool was started


def test_linked_keys_are_swept_together(tmp_path):
    linked = SWEEP.replace(
        '"run.duration" = [0.5, 30.0]', '"run.duration+params.vmax" = [[0.5, 1.0], [30.0, 3.0]]'
    )
    sweep = read_sweep(write_sweep(tmp_path, linked))
    cells = expand_cells(sweep)
    assert len(cells) == 2
    base = tomllib.loads(BASE)
    configs = [build_config(sweep, base, cell, 0) for cell in cells]
    assert [(c.run.duration, c.params.vmax) for c in configs] == [(0.5, 1.0), (30.0, 3.0)]
    bad = SWEEP.replace(
        '"run.duration" = [0.5, 30.0]', '"run.duration+params.vmax" = [[0.5], [30.0, 3.0]]'
    )
    with pytest.raises(ConfigError, match="lists of 2"):
        read_sweep(write_sweep(tmp_path, bad, name="bad.toml"))


def test_order_cells_runs_every_seed_of_a_cell_before_the_next(tmp_path):
    seeds_first = read_sweep(write_sweep(tmp_path, SWEEP))
    cells_first = read_sweep(write_sweep(tmp_path, 'order = "cells"\n' + SWEEP, "cells.toml"))
    cells = expand_cells(seeds_first)
    ids = [cell.id for cell in cells]
    assert [(s, c.id) for s, c in _run_order(seeds_first, cells)] == [
        (0, ids[0]), (0, ids[1]), (1, ids[0]), (1, ids[1])
    ]  # fmt: skip
    assert [(s, c.id) for s, c in _run_order(cells_first, cells)] == [
        (0, ids[0]), (1, ids[0]), (0, ids[1]), (1, ids[1])
    ]  # fmt: skip
    base = tomllib.loads(BASE)  # the order is no part of what the results mean
    assert sweep_definition(seeds_first, base) == sweep_definition(cells_first, base)


def test_toml_values_read_back_with_their_type():
    for value in [0.1, 1, 1.0, 1e-05, -3, True, "robust", 'a"b\\c\n\x7f', [1, 4], [[0.0, 1]],
                  {"p": 0.1, "r": [1]}, float("inf")]:  # fmt: skip
        key, parsed = parse_override(f"k={toml_value(value)}")
        assert key == "k"
        assert parsed == value and type(parsed) is type(value), value


# --------------------------------------------------------------------------- statistics


def test_wilson_interval_known_values():
    def close(a, b):
        return all(math.isclose(x, y, abs_tol=5e-5) for x, y in zip(a, b, strict=True))

    assert close(wilson_interval(0, 10), (0.0, 0.2775))
    assert close(wilson_interval(10, 10), (0.7225, 1.0))
    assert close(wilson_interval(5, 10), (0.2366, 0.7634))
    assert close(wilson_interval(1, 10), (0.0179, 0.4042))
    assert close(wilson_interval(27, 30), (0.7438, 0.9654))
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    lo, hi = wilson_interval(3, 7)
    assert close(wilson_interval(4, 7), (1 - hi, 1 - lo))  # symmetric
    lo99, hi99 = wilson_interval(3, 7, confidence=0.99)
    assert lo99 < lo and hi99 > hi
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


# --------------------------------------------------------------------------- a real sweep


def test_a_small_sweep_writes_results_table_and_plots(small):
    sweep, out, rows = small
    assert len(rows) == 4
    lines = jsonl_lines(out)
    assert len(lines) == 4
    records = [json.loads(line) for line in lines]
    assert {(r["cell"], r["seed"]) for r in records} == {
        (c.id, s) for c in expand_cells(sweep) for s in (0, 1)
    }
    for r in records:
        assert r["error"] is None
        assert r["values"] == {"run.duration": r["values"]["run.duration"], "params.v0": 0.2}
        assert r["formed"] is (r["values"]["run.duration"] == 30.0)
        assert r["connected"] is True
        assert r["stop_reason"] == ("formed" if r["formed"] else "duration")
        assert (r["time_to_form"] is not None) is r["formed"]
        assert r["wall"] >= 0 and math.isfinite(r["formation_error"])

    table = csv_rows(out / TABLE_CSV_NAME)
    assert [t["run.duration"] for t in table] == ["0.5", "30.0"]
    short, long = table
    assert (short["runs"], short["formed"], short["errors"], short["disconnected"]) == (
        "2",
        "0",
        "0",
        "0",
    )
    assert (long["runs"], long["formed"], long["success_rate"]) == ("2", "2", "1.0")
    assert short["time_to_form_median"] == "" and float(long["time_to_form_median"]) > 0
    assert float(long["time_to_form_max"]) >= float(long["time_to_form_mean"])
    lo, hi = wilson_interval(0, 2)
    assert (float(short["wilson_lo"]), float(short["wilson_hi"])) == (lo, hi)

    assert len(csv_rows(out / "results.csv")) == 4
    markdown = (out / TABLE_MD_NAME).read_text().splitlines()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in markdown]
    assert len(markdown) == 4 and cells[0][:3] == ["run.duration", "params.v0", "runs"]
    assert cells[0][5] == "Wilson 95%" and cells[3][5] == "[0.342, 1.000]"
    assert cells[2][:4] == ["0.5", "0.2", "2", "0"] and cells[3][:4] == ["30.0", "0.2", "2", "2"]
    assert set(cells[1][0]) == set("-:") and cells[1][2].endswith(":")  # numbers right-aligned
    for key in ("run.duration", "params.v0"):
        assert (out / f"{key}.png").read_bytes().startswith(PNG_MAGIC)
    definition = json.loads((out / DEFINITION_NAME).read_text())["definition"]
    assert definition["seeds"] == [0, 2] and definition["base_config"]["swarm"]["n"] == 4


def test_a_rerun_does_only_the_missing_run_and_drops_a_torn_line(small, tmp_path, capsys):
    sweep, _, _ = small
    out = copy_of(small, tmp_path)
    table_before = (out / TABLE_CSV_NAME).read_text()
    lines = jsonl_lines(out)
    missing = json.loads(lines[-1])
    torn = lines[-1][: len(lines[-1]) // 2]  # a run killed while its line was written
    (out / RESULTS_NAME).write_text("\n".join(lines[:-1]) + "\n" + torn)

    rows = run_sweep(sweep, out, workers=2, quiet=True)

    assert [(r["cell"], r["seed"]) for r in rows] == [(missing["cell"], missing["seed"])]
    assert "3 of 4 runs already in" in capsys.readouterr().out
    now = jsonl_lines(out)
    assert len(now) == 4 and all(json.loads(line) for line in now)
    assert (out / TABLE_CSV_NAME).read_text() == table_before


def test_a_finished_sweep_reruns_nothing_and_rewrites_its_outputs(small, tmp_path):
    sweep, _, _ = small
    out = copy_of(small, tmp_path)
    table_before = (out / TABLE_CSV_NAME).read_text()
    for name in (TABLE_CSV_NAME, TABLE_MD_NAME, "results.csv", "run.duration.png"):
        (out / name).unlink()
    assert run_sweep(sweep, out, workers=2, quiet=True) == []
    assert (out / TABLE_CSV_NAME).read_text() == table_before
    assert (out / "run.duration.png").read_bytes().startswith(PNG_MAGIC)
    assert len(jsonl_lines(out)) == 4


@pytest.mark.parametrize(
    ("change", "what"),
    [
        (("seeds = 2", "seeds = 3"), "seeds"),
        (("[0.2]", "[0.25]"), "grid"),
        (('"run.metric_period" = 0.5', '"run.metric_period" = 1.0'), "set"),
    ],
)
def test_a_different_sweep_in_the_same_directory_is_refused(small, tmp_path, change, what):
    out = copy_of(small, tmp_path)
    before = (out / RESULTS_NAME).read_text()
    other = read_sweep(write_sweep(tmp_path / "other", SWEEP.replace(*change)))
    with pytest.raises(ExperimentError, match=f"different sweep \\(different {what}\\)"):
        run_sweep(other, out, workers=2, quiet=True)
    assert (out / RESULTS_NAME).read_text() == before


def test_an_edited_base_config_is_a_different_sweep(small, tmp_path):
    out = copy_of(small, tmp_path)
    path = write_sweep(tmp_path / "other", SWEEP)
    (path.parent / "base.toml").write_text(BASE.replace("r = 3.0", "r = 3.5"))
    with pytest.raises(ExperimentError, match="different base_config"):
        run_sweep(read_sweep(path), out, workers=2, quiet=True)


def test_results_without_a_definition_are_refused(small, tmp_path):
    sweep, _, _ = small
    out = copy_of(small, tmp_path)
    (out / DEFINITION_NAME).unlink()
    with pytest.raises(ExperimentError, match=f"no readable {DEFINITION_NAME}"):
        run_sweep(sweep, out, workers=2, quiet=True)


# --------------------------------------------------------------------------- plots


def test_plot_lines_one_per_series_value_and_categorical_x(tmp_path):
    data = tomllib.loads(
        'base = "b.toml"\nseeds = 2\n[grid]\n"faults.loss" = [0.0, 0.1]\n'
        '"agent.variant" = ["paper", "robust"]\n"swarm.n" = [4]\n'
    )
    sweep = parse_sweep(data, tmp_path / "s.toml")
    cells = expand_cells(sweep)
    rows = [
        {"cell": c.id, "seed": s, "formed": s == 0 or i == 0, "time_to_form": 2.0 + s,
         "connected": True, "error": None}
        for i, c in enumerate(cells) for s in (0, 1)
    ]  # fmt: skip
    summaries = aggregate(cells, rows)
    assert [s.formed for s in summaries] == [2, 1, 1, 1]
    assert plot_keys(sweep) == ["faults.loss", "swarm.n"]
    lines, ticks = plot_lines(sweep, summaries, "faults.loss")
    assert ticks is None
    assert [line.label for line in lines] == ["agent.variant=paper", "agent.variant=robust"]
    assert lines[0].x == (0.0, 0.1) and lines[0].rate == (1.0, 0.5)
    assert lines[0].time == (2.5, 2.0) and lines[0].time_hi == (3.0, 2.0)

    categorical = parse_sweep(
        {"base": "b.toml", "seeds": 1, "grid": {"clocks.phase": ["aligned", "random"]}},
        tmp_path / "c.toml",
    )
    cells = expand_cells(categorical)
    summaries = aggregate(cells, [{"cell": cells[0].id, "seed": 0, "formed": False}])
    lines, ticks = plot_lines(categorical, summaries, "clocks.phase")
    assert ticks == ["aligned", "random"] and [line.label for line in lines] == [""]
    assert lines[0].x == (0.0, 1.0) and lines[0].rate[0] == 0.0 and math.isnan(lines[0].rate[1])
    target = plot_key(categorical, summaries, "clocks.phase", tmp_path / "phase.png")
    assert target.read_bytes().startswith(PNG_MAGIC)


# --------------------------------------------------------------------------- the CLI


def test_cli_exit_2_for_a_bad_sweep_file(tmp_path, capsys):
    path = write_sweep(tmp_path, SWEEP.replace("seeds = 2", "seeds = -2"))
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert f"zenform: {path}: seeds: expected" in capsys.readouterr().err
    path = write_sweep(tmp_path, SWEEP.replace("[0.2]", '["fast"]'))
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "params.v0=fast, seed 0: " in capsys.readouterr().err
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--set", "params.nope=1"]) == 2
    assert "--set: params.nope: unknown key" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_records_a_run_that_raises_as_an_error_row(tmp_path, capsys):
    # The second start is disconnected: the config is valid, the run raises.
    text = (
        'base = "base.toml"\nseeds = 1\n[grid]\n"swarm.positions" = [\n'
        "  [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]],\n"
        "  [[0.0, 0.0], [50.0, 0.0], [0.0, 50.0], [50.0, 50.0]],\n]\n"
    )
    path = write_sweep(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2", "--quiet"]) == 1
    printed = capsys.readouterr().out
    assert f"table:   {out / TABLE_MD_NAME}" in printed
    assert f"plot:    {out / 'swarm.positions.png'}" in printed
    assert "| swarm.positions" in printed and "1 runs raised an error" in printed
    bad = [r for r in read_results(out / RESULTS_NAME) if r["error"] is not None]
    assert len(bad) == 1 and "connected" in bad[0]["error"] and bad[0]["formed"] is None
    table = csv_rows(out / TABLE_CSV_NAME)
    assert [(t["runs"], t["formed"], t["errors"]) for t in table] == [
        ("1", "1", "0"),
        ("0", "0", "1"),
    ]


def test_ctrl_c_stops_the_pool_keeps_the_results_and_exits_130(tmp_path):
    # Runs of ~0.5 s (they never stop early), far more than the test waits for.
    text = SWEEP.replace("seeds = 2", "seeds = 400").replace(
        '"run.metric_period" = 0.5', '"run.stop_when_formed" = false'
    ).replace("[0.5, 30.0]", "[100.0]")  # fmt: skip
    path = write_sweep(tmp_path, text)
    out = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-m", "zenform.experiments.cli", "sweep", str(path), "--out", str(out),
         "--workers", "2"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # its own process group: Ctrl-C reaches it and its workers
    )  # fmt: skip
    try:
        until = time.monotonic() + 60
        while not ((out / RESULTS_NAME).is_file() and jsonl_lines(out)):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < until, "no run finished within 60 s"
            time.sleep(STEP)
        os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C at a terminal does
        _, err = process.communicate(timeout=30)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    records = [json.loads(line) for line in jsonl_lines(out)]
    assert 1 <= len(records) < 400
    assert all(r["error"] is None for r in records)  # interrupted runs are not recorded


def test_a_grid_value_is_written_as_the_grid_gives_it(tmp_path):
    """0 beside 0.1 stays 0 in the tables, as in the cell's id (no float column)."""
    sweep = parse_sweep({"base": "b.toml", "seeds": 1, "grid": {"faults.loss": [0, 0.1]}},
                        tmp_path / "s.toml")  # fmt: skip
    cells = expand_cells(sweep)
    rows = [{"cell": c.id, "values": c.as_dict(), "seed": 0, "formed": i == 0,
             "time_to_form": 3.0 if i == 0 else None, "connected": True, "error": None}
            for i, c in enumerate(cells)]  # fmt: skip
    assert [c.id for c in cells] == ["faults.loss=0", "faults.loss=0.1"]
    table = list(csv.DictReader(io.StringIO(table_csv(sweep, aggregate(cells, rows)))))
    assert [(t["faults.loss"], t["formed"], t["time_to_form_median"]) for t in table] == [
        ("0", "1", "3.0"), ("0.1", "0", "")]
    runs = list(csv.DictReader(io.StringIO(results_csv(sweep, rows))))
    assert [(r["faults.loss"], r["time_to_form"]) for r in runs] == [("0", "3.0"), ("0.1", "")]
