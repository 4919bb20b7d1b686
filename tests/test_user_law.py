"""A law of the user's own, run from a directory outside the repository (docs/writing-a-law.md).

The law, its config and its sweep are the code blocks of docs/writing-a-law.md, written
into a temporary directory: the page is what runs. Each command is the real `zenform`
console script in a subprocess, from that directory.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from notebookrun import execute

from zenform.experiments.errors import ConfigError
from zenform.experiments.run.config import config_to_toml, load_config
from zenform.experiments.run.launch import _summary_from_log
from zenform.experiments.run.summary import check_summary
from zenform.experiments.sweep.grid import RESULTS_NAME
from zenform.experiments.view.live import LiveRun
from zenform.experiments.view.replay import RunLog
from zenform.world.runlog import LOG_NAME, LogWriter, pose_record, read_log

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "writing-a-law.md"
_SCRIPT = Path(sys.executable).with_name("zenform")
ZENFORM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "zenform.experiments.cli"]
TIMEOUT = 300  # s; a guard against a hung process, not a wait
SPEC = "mylaws.rendezvous:Rendezvous"


def _blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", DOC.read_text(), re.S)


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory of the user's own: the page's law, config and sweep."""
    home = tmp_path_factory.mktemp("user-law")
    assert ROOT not in home.parents
    (home / "mylaws").mkdir()
    (home / "mylaws" / "__init__.py").write_text("")
    [law] = _blocks("python")
    config, sweep = _blocks("toml")
    (home / "mylaws" / "rendezvous.py").write_text(law)
    (home / "rendezvous.toml").write_text(config)
    (home / "rendezvous-loss.toml").write_text(sweep)
    return home


def zenform(home: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """`zenform ARGS` from `home`, which is not on the path Python imports from."""
    result = subprocess.run(
        [*ZENFORM, *args], cwd=home, capture_output=True, text=True, timeout=TIMEOUT
    )
    assert result.returncode == 0, result.stderr
    return result


@pytest.mark.parametrize("sets", [[], ['run.mode="async"', "faults.loss=0.2"]])
def test_the_law_forms_in_lockstep_and_under_loss(home: Path, sets: list[str]) -> None:
    name = "lockstep" if not sets else "async-loss"
    zenform(home, "sim", "rendezvous.toml", "--out", f"runs/{name}",
            *[a for s in sets for a in ("--set", s)])  # fmt: skip
    out = home / "runs" / name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["law"] == SPEC and summary["engine"] == "reference"
    assert summary["law_params"] == {"gain": 0.3}
    assert summary["formed"] and summary["connected"] and summary["stop_reason"] == "formed"
    assert summary["formation_error"] <= 0.25  # the law's own metric: its radius
    messages = summary["messages"]
    if sets:
        assert summary["timing"] == "async"
        assert 0.15 < messages["dropped"] / (messages["dropped"] + messages["delivered"]) < 0.25
    else:
        assert messages["dropped"] == 0
    records = read_log(out / "log.msgpack").records
    assert records[0]["law"] == SPEC
    agents = [r for r in records if r["kind"] == "agents"]
    assert agents and len(agents[0]["mx"]) == 20 and len(agents[-1]["my"]) == 20
    # the estimates agree: every robot's meeting point is the same, nearly
    assert max(agents[-1]["mx"]) - min(agents[-1]["mx"]) < 0.25
    metrics = [r for r in records if r["kind"] == "metric"]
    assert metrics[-1]["formed"] and not metrics[0]["formed"]
    assert (out / "trajectories.png").stat().st_size > 0
    assert 'law = "mylaws.rendezvous:Rendezvous"' in (out / "config.toml").read_text()


def test_launched_one_process_a_robot_in_both_modes(home: Path) -> None:
    """`zenform launch`: real Zenoh sessions, each robot importing the law in its process."""
    zenform(home, "launch", "rendezvous.toml", "--quiet", "--out", "runs/launch-lockstep")
    zenform(home, "sim", "rendezvous.toml", "--out", "runs/sim-lockstep")
    launched, simulated = (
        json.loads((home / "runs" / name / "summary.json").read_text())
        for name in ("launch-lockstep", "sim-lockstep")
    )
    assert launched["formed"] and launched["law"] == SPEC
    # lockstep over Zenoh is the synchronous system: the same trajectory as sim
    assert launched["final_positions"] == simulated["final_positions"]
    assert launched["steps"] == simulated["steps"]
    zenform(home, "launch", "rendezvous.toml", "--quiet", "--set", 'run.mode="async"',
            "--set", "faults.loss=0.2", "--out", "runs/launch-async")  # fmt: skip
    summary = json.loads((home / "runs/launch-async/summary.json").read_text())
    assert summary["formed"] and summary["connected"] and summary.get("error") is None
    assert summary["messages"]["dropped"] > 0 and summary["messages"]["rejected_total"] == 0
    assert len(summary["processes"]["agents"]) == 20
    zenform(home, "report", "runs/launch-async", "--animation", "none")
    report = (home / "runs/launch-async/report.md").read_text()
    assert f"| law | {SPEC} |" in report and "formed (the law's own metric) | yes" in report
    assert "Definition 2.1" not in report and "K̄" not in report  # the paper's law's words
    assert (home / "runs/launch-async/report_error.png").exists()


def test_a_sweep_under_faults_and_its_report(home: Path) -> None:
    zenform(home, "sweep", "rendezvous-loss.toml", "--out", "runs/sweep")
    rows = [
        json.loads(line) for line in (home / "runs/sweep" / RESULTS_NAME).read_text().splitlines()
    ]
    assert len(rows) == 8 and {r["values"]["faults.loss"] for r in rows} == {0.0, 0.3}
    assert all(r["error"] is None and r["formed"] for r in rows), rows
    zenform(home, "report", "runs/sweep")
    report = (home / "runs/sweep" / "report.md").read_text()
    assert "faults.loss" in report and (home / "runs/sweep" / "report_sweep.png").exists()


async def test_the_live_view_decodes_its_broadcasts(home: Path) -> None:
    """`zenform view --live` of a launched run of the law: the law's fields of a robot."""
    run = home / "runs" / "live"
    launcher = subprocess.Popen(
        [*ZENFORM, "launch", "rendezvous.toml", "--quiet", "--out", str(run), "--set",
         'run.mode="async"', "--set", "run.stop_when_formed=false", "--set", "run.duration=60"],
        cwd=home, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + TIMEOUT
        while not (run / "launch.json").exists():
            assert launcher.poll() is None and time.monotonic() < deadline, "no launch.json"
            await asyncio.sleep(0.05)
        live = LiveRun(run)  # from the tests' directory: the law found where the launch did
        assert live.law_path == str(home) and live.message is None
        assert not live.rectangle and live.fields == ("mx", "my")
        stop = asyncio.Event()
        watching = asyncio.ensure_future(live.watch(stop))
        while (frame := live.frame()) is None or (robot := live.robot(7)) is None:
            assert live.state in ("connecting", "live") and time.monotonic() < deadline
            await asyncio.sleep(0.05)
        assert live.state == "live" and frame.x.shape == (20,) and frame.variables == {}
        assert set(robot["law"]) == {"mx", "my"} and all(map(math.isfinite, robot["law"].values()))
        assert "stage" not in robot and robot["id"] == 7  # none of the rectangle's variables
        stop.set()
        await watching
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGINT)
            launcher.wait(30)


def test_the_notebook_draws_the_figures_of_any_law(home: Path) -> None:
    """experiments/analysis.ipynb on a run of the law: its report's figures, none of the
    rectangle's, and no error."""
    zenform(home, "sim", "rendezvous.toml", "--set", 'run.mode="async"', "--out", "runs/nb")
    nb = execute(home / "runs" / "nb", home)
    cells = [c for c in nb.cells if c.cell_type == "code"]
    assert not [o for c in cells for o in c.outputs if o.output_type == "error"]
    drawn = {}
    for cell in (c for c in cells if "figure" in c.metadata.get("tags", [])):
        (name,) = re.findall(r"figures\.(\w+)", cell.source)
        drawn[name] = any("image/png" in o.get("data", {}) for o in cell.outputs)
    assert drawn == {"trajectories": True, "snapshots": False, "error": True,
                     "consensus": False, "rows_and_ids": False, "messages": True,
                     "timing": True}  # fmt: skip
    said = "".join(o.get("data", {}).get("text/markdown", "") for c in cells for o in c.outputs)
    assert f"this run's law is {SPEC}" in said and "its `measure`" in said


def test_a_launch_whose_world_died_is_summarised_from_its_log(home: Path, tmp_path: Path) -> None:
    """What a launch says of a run of the law whose world died: from its log (no K there)."""
    config = load_config(home / "rendezvous.toml")
    with LogWriter(tmp_path / LOG_NAME) as log:
        log.write(pose_record(3, 0.3, np.zeros((20, 2))))
        log.write({"kind": "metric", "t": 0.3, "error": 1.5, "formed": False})
    summary = check_summary(_summary_from_log(config, tmp_path))
    assert (summary.K, summary.formed, summary.formation_error, summary.steps) == (
        None, False, 1.5, 3)  # fmt: skip


def test_the_view_replays_its_positions(home: Path) -> None:
    """`zenform view` shows another law's robots (and none of the rectangle's variables)."""
    zenform(home, "sim", "rendezvous.toml", "--out", "runs/view")
    log = RunLog(home / "runs/view/log.msgpack")
    try:
        log.poll()
        start, end = log.t_range
        first, last = log.frame(start, (), []), log.frame(end, (), [])
    finally:
        log.close()
    assert first is not None and last is not None and len(last.x) == 20
    assert last.variables == {} and last.counters["formed"]
    assert max(last.x) - min(last.x) < max(first.x) - min(first.x)  # they gathered


def test_the_same_seed_gives_the_same_run(home: Path) -> None:
    for name in ("again-1", "again-2"):
        zenform(home, "sim", "rendezvous.toml", "--set", 'run.mode="async"', "--set",
                "faults.loss=0.3", "--out", f"runs/{name}")  # fmt: skip
    logs = [(home / "runs" / name / "log.msgpack").read_bytes() for name in ("again-1", "again-2")]
    assert logs[0] == logs[1]


def test_the_config_round_trips_with_its_law_table(
    home: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(home)
    config = load_config(home / "rendezvous.toml", ["law.radius=1"])
    assert dict(config.law) == {"gain": 0.3, "radius": 1.0}  # an int widened to the float
    again = home / "again.toml"
    again.write_text(config_to_toml(config))
    assert load_config(again) == config


@pytest.mark.parametrize(
    ("sets", "key", "says"),
    [
        (['agent.law="not a name"'], "agent.law", 'expected "rectangle", "triangle"'),
        (['agent.law="nowhere.at_all:Law"'], "agent.law", "cannot import nowhere.at_all"),
        (['agent.law="mylaws.rendezvous:Missing"'], "agent.law", "has no Missing"),
        (['agent.law="mylaws.rendezvous:Meeting"'], "agent.law", "Meeting is not a law"),
        (["law.speed=2.0"], "law.speed", "unknown key"),
        (["law.T=0.2"], "law.T", "set by the world"),
        (['law.gain="fast"'], "law.gain", "expected a finite float"),
        (['agent.law="rectangle"'], "law.gain", "the rectangle law's parameters"),
    ],
)
def test_a_bad_law_is_refused_with_its_key(
    home: Path, monkeypatch: pytest.MonkeyPatch, sets: list[str], key: str, says: str
) -> None:
    monkeypatch.chdir(home)
    with pytest.raises(ConfigError) as caught:
        load_config(home / "rendezvous.toml", sets)
    assert caught.value.key == key and says in str(caught.value)
