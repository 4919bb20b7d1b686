"""experiments.analysis.runs: run and sweep directories read back, whole, torn, or partial."""

import json
import math
import shutil
from pathlib import Path

import matplotlib.figure
import numpy as np
import pytest
from fakeruns import faulty_async_copy, tear

from zenform.experiments.analysis import figures, runs
from zenform.experiments.errors import ExperimentError
from zenform.experiments.run.config import load_config
from zenform.experiments.run.rundir import write_summary
from zenform.experiments.run.simulate import run_sim
from zenform.experiments.run.summary import SummaryError
from zenform.experiments.sweep.stats import wilson_interval
from zenform.world.runlog import LOG_NAME, LogWriter

FIG2 = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "paper_fig2.toml"
FIG2_FIXED_K = FIG2.with_name("paper_fig2_fixedK.toml")


@pytest.fixture(scope="module")
def fig2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fig2") / "run"
    run_sim(load_config(FIG2), out)
    return out


@pytest.fixture(scope="module")
def faulty(fig2: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return faulty_async_copy(fig2, tmp_path_factory.mktemp("faulty") / "run")


def test_a_sim_run_loads_into_arrays_and_frames(fig2: Path) -> None:
    run = runs.load_run(fig2)
    summary = json.loads((fig2 / "summary.json").read_text())
    steps = summary["steps"]
    assert run.mode == "sim" and run.n == 14 and run.name == "paper-fig2"
    assert not run.log.torn and run.log.bytes_read == (fig2 / LOG_NAME).stat().st_size
    assert run.poses.xy.shape == (steps + 1, 14, 2)  # every step, and the final pose
    np.testing.assert_allclose(run.poses.xy[-1], summary["final_positions"])
    assert len(run.agents) == steps
    for name in runs.AGENT_FIELDS:
        assert run.agents.values[name].shape == (steps, 14)
    assert run.agents.final("N").astype(int).tolist() == summary["ids"]
    assert run.agents.final("xi").astype(int).tolist() == summary["robot_rows"]
    assert len(run.deliveries) == summary["messages"]["delivered"]
    assert run.deliveries["delivered"].all()
    assert list(run.deliveries.columns) == list(runs.DELIVERY_COLUMNS)
    assert run.metrics["formed"].iloc[-1] and run.metrics["error"].iloc[-1] < 0.05
    # kinds a sim run does not write: empty frames with their columns
    for frame, columns in (
        (run.timing, runs.TIMING_COLUMNS),
        (run.rejected, runs.REJECTED_COLUMNS),
        (run.failsafe, runs.FAILSAFE_COLUMNS),
        (run.lost, runs.LOST_COLUMNS),
    ):
        assert frame.empty and list(frame.columns) == list(columns)


def test_derived_quantities_of_the_fig2_run(fig2: Path) -> None:
    run = runs.load_run(fig2)
    times = runs.stage_times(run)
    assert times.first_stage_two <= times.all_stage_two < times.formed
    assert times.formed == json.loads((fig2 / "summary.json").read_text())["time_to_form"]
    assert runs.final_rows(run) == [6, 6, 2]
    fit = runs.final_fit(run)
    assert fit is not None and fit.rows == (6, 6, 2) and fit.error < 0.05
    assert runs.consensus_K(run) == 6
    counts = runs.message_counts(run)
    assert counts["delivered"].sum() == len(run.deliveries)
    assert counts["width"].sum() == pytest.approx(run.poses.t[-1] - run.poses.t[0])
    links = runs.link_loss(run)
    assert links["decisions"].sum() == len(run.deliveries) and (links["loss"] == 0).all()
    assert runs.pose_frame(run).shape == (len(run.poses) * 14, 5)
    assert len(runs.agents_frame(run)) == len(run.agents) * 14
    rows = dict(runs.overview(run))
    assert rows["rows (robots' own ξ at the end)"] == "6, 6, 2"
    assert rows["consensus K̄"] == "6"
    # the partial third row sits where (2) as printed would not put it: both verdicts shown
    assert rows["formed (Definition 2.1, mirror images and any φ̄ accepted)"].startswith("yes")
    assert rows["formed_strict ((2) as printed, φ̄ in [0, π))"].startswith("no")
    assert "the log is complete" in rows["log"]


def test_a_torn_log_loads_and_says_how_much_was_read(fig2: Path, tmp_path: Path) -> None:
    torn = tmp_path / "torn"
    shutil.copytree(fig2, torn)
    (torn / "summary.json").unlink()  # a killed run has none
    kept, total = tear(torn, 0.6)
    run = runs.load_run(torn)
    assert run.log.torn
    assert run.log.bytes_read < kept == run.log.bytes_total < total
    assert 0 < len(run.poses) < 431 and len(run.agents) > 0 and run.end is None
    assert run.summary is None and run.n == 14  # n from the run record
    text = run.log.describe()
    assert f"read {run.log.bytes_read:,} of {kept:,} bytes" in text and "torn" in text
    rows = dict(runs.overview(run))
    assert "absent" in rows["summary.json"]
    assert rows["stopped by"].startswith("nothing")


def test_garbage_after_the_records_and_malformed_records_are_skipped(tmp_path: Path) -> None:
    run_dir = tmp_path / "odd"
    run_dir.mkdir()
    with LogWriter(run_dir / LOG_NAME) as log:
        log.write({"kind": "run", "n": 2, "mode": "async", "params": {"T": 0.1}})
        log.write({"kind": "pose", "k": 0, "t": 0.0, "x": [0.0, 1.0], "y": [0.0, 0.0]})
        log.write({"kind": "pose", "k": 1, "t": 0.1, "x": [0.0], "y": [0.0]})  # wrong length
        log.write({"kind": "pose", "k": 2, "t": 0.2, "x": [0.0, "a"], "y": [0.0, 0.0]})
        log.write({"kind": "agents", "k": 0, "t": 0.0, "K": [1, 2], "anchor": [None, True]})
        log.write({"kind": "deliveries", "k": 0, "t": 0.0, "sender": [0], "receiver": [1, 0]})
        log.write({"kind": "deliveries", "k": 1, "t": 0.1, "sender": [0, 1], "receiver": [1, 0],
                   "outcome": [0, 1], "delay": [0.01, None]})  # fmt: skip
        log.write(
            {
                "kind": "deliveries",
                "k": 2,
                "t": 0.2,
                "sender": [0, 0],
                "receiver": [1, 1],
                "outcome": [0, 2],
                "delay": [0.01, 0.02],
            }
        )  # an extra copy: left out
        log.write({"kind": "metric", "t": 0.1, "error": 1.0, "K": None, "formed": False})
        log.write({"kind": "timing", "t": 0.1, "agent": 1})  # fields missing
        log.write({"kind": "something new", "t": 0.1})
    with open(run_dir / LOG_NAME, "ab") as f:
        f.write(b"\xc1\xc1\xc1 not msgpack")
    run = runs.load_run(run_dir)
    assert run.log.torn and run.log.skipped == 3
    assert len(run.poses) == 1 and len(run.agents) == 1
    assert np.isnan(run.agents.values["anchor"][0, 0]) and run.agents.values["anchor"][0, 1] == 1
    assert "psi" not in run.agents.values  # a field no record has is not there at all
    assert run.deliveries["outcome"].tolist() == [0, 1, 0]
    assert run.deliveries["delivered"].tolist() == [True, False, True]
    assert math.isnan(run.deliveries["delay"].iloc[1])
    assert math.isnan(run.metrics["K"].iloc[0]) and not run.metrics["formed"].iloc[0]
    assert math.isnan(run.timing["interval"].iloc[0])
    assert runs.consensus_K(run) is None and runs.final_fit(run) is None
    runs.overview(run)


def test_an_empty_log_gives_empty_frames_and_every_figure_says_no_data(tmp_path: Path) -> None:
    run_dir = tmp_path / "empty"
    run_dir.mkdir()
    (run_dir / LOG_NAME).write_bytes(b"")
    run = runs.load_run(run_dir)
    assert run.n == 0 and len(run.poses) == 0 and run.deliveries.empty and run.metrics.empty
    assert run.mode == "unknown" and not run.log.torn
    assert runs.message_counts(run).empty and runs.link_loss(run).empty
    for spec in figures.RUN_FIGURES:
        fig = spec.make(run)
        assert isinstance(fig, matplotlib.figure.Figure)
        assert figures.png_bytes(fig).startswith(b"\x89PNG")


def test_the_kinds_launch_runs_add_are_read(faulty: Path) -> None:
    run = runs.load_run(faulty)
    assert run.mode == "async"
    d = run.deliveries
    assert set(d["outcome"].unique()) == {0, 1}  # the extra copies (2) are left out
    assert (d["delivered"] == (d["outcome"] == 0)).all()
    assert d.loc[~d["delivered"], "delay"].isna().all()
    assert d.loc[d["delivered"], "delay"].notna().all() and d["seq"].notna().all()
    totals = runs.message_totals(run)
    assert totals["dropped"] == (~d["delivered"]).sum() == run.summary.messages.dropped
    assert totals["rejected_reasons"] == run.summary.messages.rejected
    assert totals["rejected"] == sum(run.summary.messages.rejected.values())
    counts = runs.message_counts(run)
    assert counts["dropped"].sum() == totals["dropped"]
    assert counts["rejected"].sum() == totals["rejected"]
    links = runs.link_loss(run)
    assert 0.1 < links["dropped"].sum() / links["decisions"].sum() < 0.3
    assert sorted(run.timing["agent"].unique()) == list(range(14))
    assert run.timing["interval"].between(0.08, 0.12).mean() > 0.95
    assert run.failsafe[["agent", "reason"]].values.tolist() == [[3, "no pose"]]
    assert run.lost["agent"].tolist() == [5]
    rows = dict(runs.overview(run))
    assert "bad id" in rows["messages"] and rows["failsafe events"] == "1"
    assert rows["robots lost (liveliness)"] == "5"


def test_a_summary_that_is_not_a_summary_reads_as_absent(faulty: Path, tmp_path: Path) -> None:
    written = runs.load_run(faulty)
    assert written.summary is not None and written.summary.messages.rejected_total == 24
    copy = tmp_path / "int"
    shutil.copytree(faulty, copy)
    summary = json.loads((copy / "summary.json").read_text())
    summary["messages"]["rejected"] = 7  # an int, where a Summary has reasons and counts
    (copy / "summary.json").write_text(json.dumps(summary))
    run = runs.load_run(copy)
    assert run.summary is None  # not a Summary: the values come from the log
    in_log = run.rejected.groupby("reason")["count"].last().sum()
    assert runs.message_totals(run)["rejected"] == 24 == in_log
    assert ("summary.json", "absent: the run did not finish (values below from the log)") in (
        runs.overview(run)
    )
    with pytest.raises(SummaryError, match="rejected"):
        write_summary(copy, summary)  # nor can a writer write it


def test_bad_run_directories_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match="no such run directory"):
        runs.load_run(tmp_path / "absent")
    with pytest.raises(ExperimentError, match=r"no log\.msgpack"):
        runs.load_run(tmp_path)


def test_default_run_dir_is_the_demo_run_or_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(runs.ENV_RUN, raising=False)
    assert runs.default_run_dir() == FIG2.parents[2] / "runs" / "paper-fig2"
    monkeypatch.setenv(runs.ENV_RUN, "somewhere/else")
    assert runs.default_run_dir() == Path("somewhere/else")


# --------------------------------------------------------------------------- sweeps


def _write_jsonl(path: Path) -> None:
    cases = []
    for i, loss in enumerate([0.0] * 4 + [0.2] * 4 + [0.4] * 4):
        formed = i % 4 < {0.0: 4, 0.2: 3, 0.4: 1}[loss]
        cases.append(
            {"case": i, "faults": {"loss": loss}, "n": 14, "seed": i, "formed": formed,
             "time_to_form": 40.0 + 10 * loss + i if formed else None}
        )  # fmt: skip
    text = "\n".join(json.dumps(c) for c in cases) + '\n{"case": 12, "formed": tr'  # torn
    path.write_text(text)


def test_a_results_jsonl_sweep_loads_with_success_rates(tmp_path: Path) -> None:
    _write_jsonl(tmp_path / runs.RESULTS_JSONL)
    assert runs.is_sweep_dir(tmp_path)
    sweep = runs.load_sweep(tmp_path)
    assert len(sweep) == 12 and sweep["formed"].dtype == bool
    assert runs.sweep_parameter(sweep) == "faults.loss"
    table = runs.success_table(sweep, "faults.loss")
    assert table["x"].tolist() == [0.0, 0.2, 0.4]
    assert table["formed"].tolist() == [4, 3, 1] and table["cases"].tolist() == [4, 4, 4]
    assert ((table["lo"] <= table["rate"]) & (table["rate"] <= table["hi"])).all()
    assert table["median_time_to_form"].notna().all()
    everything = runs.success_table(sweep, None)
    assert everything["cases"].tolist() == [12] and everything["formed"].tolist() == [8]


def test_a_directory_of_run_directories_is_a_sweep(tmp_path: Path) -> None:
    for n in (2, 3, 4):
        config = load_config(
            FIG2_FIXED_K,
            [f"swarm.n={n}", f"swarm.K0=[{n},{n}]", "swarm.area=[2.0,2.0]", "run.duration=2"],
        )
        run_sim(config, tmp_path / f"case-n{n}")
    (tmp_path / "case-n4" / "summary.json").write_text('{"n": 4, "formed": tr')  # unreadable
    sweep = runs.load_sweep(tmp_path)
    assert sorted(sweep["case"]) == ["case-n2", "case-n3", "case-n4"]
    assert sweep["formed"].dtype == bool and "s1" in sweep.columns
    assert "faults.loss" in sweep.columns and "messages.delivered" in sweep.columns
    assert runs.sweep_parameter(sweep) == "n"


def test_a_results_csv_sweep_loads(tmp_path: Path) -> None:
    (tmp_path / runs.RESULTS_CSV).write_text(
        "case,delay,formed,time_to_form\n0,0.0,True,40\n1,0.1,False,\n2,0.1,1,50\n"
    )
    sweep = runs.load_sweep(tmp_path)
    assert sweep["formed"].tolist() == [True, False, True]
    assert math.isnan(sweep["time_to_form"].iloc[1])
    assert runs.sweep_parameter(sweep) == "delay"


def test_bad_sweep_directories_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match="no such sweep directory"):
        runs.load_sweep(tmp_path / "absent")
    with pytest.raises(ExperimentError, match="no cases"):
        runs.load_sweep(tmp_path)
    assert not runs.is_sweep_dir(tmp_path)


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == 1.0
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)  # nothing is known
