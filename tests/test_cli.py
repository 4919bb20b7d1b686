"""The `zenform` console script, run for real as subprocesses.

Every invocation is a whole interpreter start-up, so the module fixtures launch their
processes all at once and the tests then check one result each.
"""

import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from zenform.experiments.run.config import load_config
from zenform.world.runlog import read_log

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "experiments" / "configs"
FIG2 = CONFIGS / "paper_fig2.toml"
FIG3 = CONFIGS / "paper_fig3.toml"

_SCRIPT = Path(sys.executable).with_name("zenform")
ZENFORM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "zenform.experiments.cli"]

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TIMEOUT = 300  # s; a guard against a hung process, not a wait

# A small valid config (the control case "tiny" runs it); every bad case breaks one thing.
BASE = """\
name = "tiny"
seed = 3

[swarm]
n = 3
K0 = [1, 3]
area = [2.0, 2.0]

[params]
r = 3.0

[run]
duration = 1.0
"""

CONFIG = "{config}"  # stands for the case's config file among the names a message must hold
MISSING_FILE = "nowhere/absent.toml"  # the config of the "missing file" case; never created

# case: (config text, None for a missing file; --set overrides; names the message must hold)
BAD_CASES: dict[str, tuple[str | None, list[str], tuple[str, ...]]] = {
    "unknown key": (
        BASE.replace("n = 3\n", "n = 3\nbogus = 1\n"),
        [],
        (CONFIG, ": swarm.bogus: ", "unknown"),
    ),
    "wrong type": (BASE.replace("r = 3.0", 'r = "far"'), [], (CONFIG, ": params.r: ")),
    "out of range": (
        BASE.replace("r = 3.0", "r = 3.0\ns1 = -1.0"),
        [],
        (CONFIG, ": params.s1: ", "> 0"),
    ),
    "n = 0": (
        BASE.replace("n = 3", "n = 0").replace("K0 = [1, 3]\n", ""),
        [],
        (CONFIG, ": swarm.n: ", ">= 1"),
    ),
    "wrong type via --set": (BASE, ['swarm.n="x"'], (CONFIG, ": swarm.n: ")),
    "malformed --set": (BASE, ["seed"], ("--set", ": <override>: ", "'seed'")),
    "unknown --set key": (BASE, ["swarm.bogus=1"], ("--set", ": swarm.bogus: ", "unknown key")),
    "missing file": (None, [], (CONFIG, ": <file>: ")),
    "invalid TOML": ("[swarm\nn = 3\n", [], (CONFIG, ": <file>: ")),
    "disconnected positions": (
        BASE.replace("n = 3", "n = 2")
        .replace("K0 = [1, 3]", "K0 = [1, 2]")
        .replace("area = [2.0, 2.0]", "positions = [[0.0, 0.0], [10.0, 0.0]]"),
        [],
        (CONFIG, ": swarm.positions: ", "connected"),
    ),
    "faults.loss": (BASE + "\n[faults]\nloss = 0.1\n", [], (CONFIG, ": faults.loss: ")),
    "clocks.skew": (BASE + "\n[clocks]\nskew = 0.01\n", [], (CONFIG, ": clocks.skew: ")),
}

Run = tuple[subprocess.CompletedProcess[str], Path, Path]  # (result, config, out)


def _launch_all(jobs: dict[str, tuple[Path, Path, list[str], list[str]]]) -> dict[str, Run]:
    """Run `zenform sim CONFIG --out OUT [extra] [--set ...]` for every job, concurrently."""
    started = {}
    for name, (config, out, extra, overrides) in jobs.items():
        sets = [arg for o in overrides for arg in ("--set", o)]
        args = [*ZENFORM, "sim", str(config), "--out", str(out), *extra, *sets]
        process = subprocess.Popen(
            args, cwd=out.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        started[name] = (process, args, config, out)
    done = {}
    for name, (process, args, config, out) in started.items():
        try:
            stdout, stderr = process.communicate(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
            raise
        done[name] = (
            subprocess.CompletedProcess(args, process.returncode, stdout, stderr),
            config,
            out,
        )
    return done


@pytest.fixture(scope="module")
def refusals(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    jobs = {}
    for case, (text, overrides, _) in BAD_CASES.items():
        where = tmp_path_factory.mktemp("bad")
        config = where / MISSING_FILE
        if text is not None:
            config = where / "bad.toml"
            config.write_text(text)
        jobs[case] = (config, where / "run", [], overrides)
    return _launch_all(jobs)


@pytest.fixture(scope="module")
def good_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    where = tmp_path_factory.mktemp("good")
    tiny = where / "tiny.toml"
    tiny.write_text(BASE)
    quiet = ["--quiet"]
    return _launch_all(
        {
            "tiny": (tiny, where / "tiny", quiet, []),
            "fig2": (FIG2, where / "fig2", quiet, []),
            "fig3": (FIG3, where / "fig3", quiet, []),
            "seed8a": (FIG2, where / "seed8a", quiet, ["seed=8"]),
            "seed8b": (FIG2, where / "seed8b", quiet, ["seed=8"]),
        }
    )


def _ok(run: Run) -> tuple[Path, dict]:
    result, _, out = run
    assert result.returncode == 0, result.stderr
    return out, json.loads((out / "summary.json").read_text())


# --------------------------------------------------------------------------- bad input


def test_the_base_of_the_bad_cases_is_valid(good_runs: dict[str, Run]) -> None:
    out, summary = _ok(good_runs["tiny"])
    assert summary["n"] == 3
    assert (out / "log.msgpack").is_file()


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_is_refused_with_one_line(refusals: dict[str, Run], case: str) -> None:
    result, config, out = refusals[case]
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("zenform: ")
    assert "expected" in line
    for name in BAD_CASES[case][2]:
        name = str(config) if name == CONFIG else name
        assert name in line, (name, line)
    assert result.stdout == ""
    # Nothing was started.
    assert not (out / "summary.json").exists()
    assert not (out / "log.msgpack").exists()
    assert not (out / "trajectories.png").exists()


# --------------------------------------------------------------------------- good runs


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_fig2_writes_the_run_directory(good_runs: dict[str, Run]) -> None:
    result = good_runs["fig2"][0]
    out, summary = _ok(good_runs["fig2"])
    assert result.stderr == ""  # --quiet: no progress line
    assert "formed" in result.stdout

    original = load_config(FIG2)
    assert load_config(out / "config.toml") == original

    contract = {
        "n",
        "mode",
        "seed",
        "K",
        "formed",
        "formation_error",
        "time_to_form",
        "steps",
        "final_time",
        "final_positions",
        "rows",
        "messages",
        "params",
    }
    assert contract <= set(summary)
    assert type(summary["n"]) is int and summary["n"] == 14
    assert isinstance(summary["mode"], str) and summary["mode"]
    assert summary["seed"] == 7
    assert summary["K"] == 6
    assert summary["formed"] is True
    assert isinstance(summary["formation_error"], float)
    assert 0.0 <= summary["formation_error"] <= 0.01 * original.params.s1
    assert isinstance(summary["time_to_form"], float)
    assert 0.0 < summary["time_to_form"] <= summary["final_time"]
    assert type(summary["steps"]) is int and summary["steps"] >= 1
    assert math.isclose(summary["final_time"], summary["steps"] * original.params.T)
    assert summary["final_time"] <= original.run.duration
    assert summary["rows"] == [6, 6, 2]

    final = summary["final_positions"]
    assert len(final) == 14
    assert all(
        len(p) == 2 and all(isinstance(c, float) and math.isfinite(c) for c in p) for p in final
    )

    messages = summary["messages"]
    assert set(messages) == {"sent", "delivered", "dropped", "rejected", "rejected_total"}
    counts = [v for k, v in messages.items() if k != "rejected"]
    assert all(type(v) is int and v >= 0 for v in counts)
    assert messages["sent"] == 14 * summary["steps"]  # one broadcast per robot per step
    assert messages["delivered"] > 0
    assert messages["dropped"] == 0
    assert messages["rejected"] == {} and messages["rejected_total"] == 0

    p = original.params
    assert summary["params"] == {
        "s1": p.s1,
        "s2": p.s2,
        "r": p.r,
        "T": p.T,
        "v0": p.v0,
        "vmax": p.vmax,
    }

    log = read_log(out / "log.msgpack")
    assert log.complete
    assert log.records[0]["kind"] == "run" and log.records[-1]["kind"] == "end"
    last_pose = list(log.of_kind("pose"))[-1]
    assert [list(xy) for xy in zip(last_pose["x"], last_pose["y"], strict=True)] == final
    assert sum(len(d["sender"]) for d in log.of_kind("deliveries")) == messages["delivered"]

    png = (out / "trajectories.png").read_bytes()
    assert len(png) > 10_000
    width, height = _png_size(png)
    assert width >= 200 and height >= 200


def test_fig3_forms_rows_10_5(good_runs: dict[str, Run]) -> None:
    _, summary = _ok(good_runs["fig3"])
    assert summary["n"] == 15
    assert summary["formed"] is True
    assert summary["K"] == 10
    assert summary["rows"] == [10, 5]
    assert summary["formation_error"] <= 0.01 * load_config(FIG3).params.s1


def _first_pose(out: Path) -> list[list[float]]:
    pose = next(read_log(out / "log.msgpack").of_kind("pose"))
    assert pose["k"] == 0
    return [pose["x"], pose["y"]]


def test_seed_changes_the_start(good_runs: dict[str, Run]) -> None:
    out7, summary7 = _ok(good_runs["fig2"])
    out8, summary8 = _ok(good_runs["seed8a"])
    assert load_config(out8 / "config.toml") == load_config(FIG2, ["seed=8"])
    assert summary7["seed"] == 7 and summary8["seed"] == 8
    assert _first_pose(out8) != _first_pose(out7)
    assert summary8["final_positions"] != summary7["final_positions"]


def test_same_seed_same_run(good_runs: dict[str, Run]) -> None:
    out_a, summary_a = _ok(good_runs["seed8a"])
    out_b, summary_b = _ok(good_runs["seed8b"])
    assert _first_pose(out_a) == _first_pose(out_b)
    assert summary_a["final_positions"] == summary_b["final_positions"]
    assert summary_a["steps"] == summary_b["steps"]
    assert summary_a["messages"] == summary_b["messages"]
    assert summary_a["formation_error"] == summary_b["formation_error"]


def test_ctrl_c_keeps_what_was_done(tmp_path: Path) -> None:
    import signal
    import time

    out = tmp_path / "run"
    # a shell that ran this suite in the background left SIGINT ignored, and an ignored
    # signal stays ignored across exec: the sim must start with Ctrl-C as a terminal has it
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = _start_sim(out)
    finally:
        signal.signal(signal.SIGINT, inherited)
    log = out / "log.msgpack"
    deadline = time.monotonic() + TIMEOUT
    while not (log.exists() and len(read_log(log).records) > 300):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run never got going"
        time.sleep(0.05)  # polling interval, not a wait for an event
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "interrupted"
    contents = read_log(log)
    assert contents.complete
    end = [r for r in contents.records if r["kind"] == "end"]
    assert end and end[0]["steps"] == summary["steps"] > 0
    assert (out / "trajectories.png").read_bytes().startswith(PNG_MAGIC)


def _start_sim(out: Path) -> subprocess.Popen[str]:
    """A long Fig. 2 sim writing its run directory to `out`."""
    return subprocess.Popen(
        [
            *ZENFORM,
            "sim",
            str(FIG2),
            "--out",
            str(out),
            "--quiet",
            "--set",
            "run.stop_when_formed=false",
            "--set",
            "run.duration=100000.0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
