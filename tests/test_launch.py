"""The distributed runtime end to end: real processes, real Zenoh sessions on loopback."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from waiting import alive, wait_for

from zenform.experiments.run.fleet import child_processes
from zenform.transport.session import free_port, loopback
from zenform.world.runlog import read_log

ROOT = Path(__file__).resolve().parent.parent
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
ZENFORM = [sys.executable, "-m", "zenform.experiments.cli"]
STOP_DEADLINE = 5.0  # s: every child gone after SIGINT to the launcher


def zenform(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*ZENFORM, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def count_kind(path: Path, kind: str) -> int:
    if not path.exists():
        return 0
    return sum(1 for _ in read_log(path).of_kind(kind))


def test_lockstep_launch_equals_sim(tmp_path):
    sim = zenform("sim", str(FIG2), "--out", str(tmp_path / "sim"), "--quiet")
    assert sim.returncode == 0, sim.stderr
    ls = zenform(
        "launch", str(FIG2), "--set", 'run.mode="lockstep"', "--out", str(tmp_path / "ls"),
        "--quiet",
    )  # fmt: skip
    assert ls.returncode == 0, ls.stderr + (tmp_path / "ls" / "stderr.log").read_text()

    a = json.loads((tmp_path / "sim" / "summary.json").read_text())
    b = json.loads((tmp_path / "ls" / "summary.json").read_text())
    assert b["mode"] == "lockstep" and b["formed"] and b["rows"] == [6, 6, 2]
    assert b["steps"] == a["steps"]
    diff = np.abs(np.array(a["final_positions"]) - np.array(b["final_positions"])).max()
    assert diff <= 1e-9

    log_a, log_b = (
        read_log(tmp_path / "sim" / "log.msgpack"),
        read_log(tmp_path / "ls" / "log.msgpack"),
    )
    assert log_b.complete
    for kind, fields in (
        ("pose", ("x", "y")),
        ("agents", ("K", "psi", "phi", "xi", "N", "stage", "anchor", "descending", "calm")),
    ):
        ra, rb = list(log_a.of_kind(kind)), list(log_b.of_kind(kind))
        assert len(ra) == len(rb) > 400
        for x, y in zip(ra, rb, strict=True):
            assert x["k"] == y["k"]
            for f in fields:
                np.testing.assert_allclose(np.array(y[f], float), np.array(x[f], float), atol=1e-9)
    # same links delivered in every round
    da, db = list(log_a.of_kind("deliveries")), list(log_b.of_kind("deliveries"))
    assert [r["sender"] for r in da] == [r["sender"] for r in db]

    processes = b["processes"]
    assert isinstance(processes["world"], int) and len(set(processes["agents"])) == 14
    assert b["exit_codes"] == {"world": 0, "agents": [0] * 14}
    left = [c for c in child_processes(os.getpid()).values() if "zenform.experiments.cli" in c]
    assert not left  # nothing left behind


@contextlib.contextmanager
def stepping_launch(out: Path, *sets: str):
    """An async launch of paper_fig2, once its agents step: (launcher, its children)."""
    args = [*ZENFORM, "launch", str(FIG2), "--out", str(out), "--quiet"]
    for s in ('run.mode="async"', *sets):
        args += ["--set", s]
    launcher = subprocess.Popen(
        args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        wait_for(lambda: count_kind(out / "log.msgpack", "timing") > 14 * 3, 60, "agents stepping")
        yield launcher, child_processes(launcher.pid)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(10)


def test_sigint_to_the_launcher_stops_every_child_within_5_s(tmp_path):
    out = tmp_path / "run"
    with stepping_launch(out) as (launcher, kids):
        assert len(kids) == 15  # the world and 14 agents
        launcher.send_signal(signal.SIGINT)
        sent = time.monotonic()
        wait_for(lambda: not any(alive(p) for p in kids), STOP_DEADLINE + 1, "children to exit")
        gone_after = time.monotonic() - sent
        launcher.wait(10)
    assert gone_after <= STOP_DEADLINE
    assert launcher.returncode == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "interrupted"
    assert set(summary["processes"]["agents"]) | {summary["processes"]["world"]} == set(kids)
    log = read_log(out / "log.msgpack")
    assert log.complete and list(log.of_kind("end"))


def test_kill_9_of_the_world_keeps_the_log_and_the_agents_stop(tmp_path):
    out = tmp_path / "run"
    with stepping_launch(out) as (launcher, kids):
        (world,) = [pid for pid, cmd in kids.items() if " world " in cmd]
        before = count_kind(out / "log.msgpack", "pose")
        os.kill(world, signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=30)
    assert launcher.returncode == 1
    assert "the world" in stderr and "-9" in stderr
    assert not any(alive(p) for p in kids)

    log = read_log(out / "log.msgpack")
    poses = list(log.of_kind("pose"))
    assert len(poses) >= before > 0
    assert not list(log.of_kind("end"))  # it died: the log stops at that moment
    summary = json.loads((out / "summary.json").read_text())
    assert "world" in summary["error"] and summary["exit_codes"]["world"] == -9

    # Every agent noticed the world's token vanish and stopped commanding motion.
    for robot in range(14):
        records = list(read_log(out / f"agent-{robot}.msgpack").records)
        failsafe = [r for r in records if r["kind"] == "failsafe"]
        assert any(r["reason"] == "world lost" for r in failsafe), (robot, records)


def test_world_and_agents_started_separately_over_an_endpoint(tmp_path):
    """The multi-host recipe of the README, on loopback: three commands, one endpoint."""
    endpoint = loopback(free_port())
    out = tmp_path / "run"
    credentials = tmp_path / "credentials.json"  # the world makes it
    world = subprocess.Popen(
        [*ZENFORM, "world", str(FIG2), "--set", 'run.mode="lockstep"', "--listen", endpoint,
         "--run", "two-hosts", "--out", str(out), "--quiet", "--credentials", str(credentials)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wait_for(credentials.exists, 60, "the world's credentials file")
    agents = [
        subprocess.Popen(
            [
                *ZENFORM,
                "agent",
                "--run",
                "two-hosts",
                "--connect",
                endpoint,
                "--id",
                ids,
                "--credentials",
                str(credentials),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for ids in ("0-6", "7-13")
    ]
    try:
        _, world_err = world.communicate(timeout=180)
        codes = [a.wait(30) for a in agents]
    finally:
        for p in (world, *agents):
            if p.poll() is None:
                p.kill()
    assert world.returncode == 0, world_err
    assert codes == [0, 0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["formed"] and summary["rows"] == [6, 6, 2]


def test_a_missing_robot_is_named_and_the_run_stops(tmp_path):
    """A world whose robots never come: the error names them; nothing hangs."""
    out = tmp_path / "run"
    result = zenform(
        "world", str(FIG2), "--set", "run.start_timeout=2.0", "--listen",
        loopback(free_port()), "--run", "lonely", "--out", str(out), "--quiet", "--insecure",
        timeout=60,
    )  # fmt: skip
    assert result.returncode == 1
    assert "robots 0, 1, 2" in result.stderr and "did not come up" in result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "error"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["agent", "--run", "x", "--id", "3-1", "--insecure"], "--id"),
        (["agent", "--run", "a/b", "--id", "1", "--timeout", "1", "--insecure"], "run name"),
        (["agent", "--run", "x", "--id", "1", "--connect", "localhost", "--insecure"], "endpoint"),
    ],
)
def test_bad_agent_arguments_exit_2_with_one_line(args, message):
    result = zenform(*args, timeout=30)
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_a_robot_that_dies_is_named_with_its_exit_code(tmp_path):
    out = tmp_path / "run"
    with stepping_launch(out) as (launcher, kids):
        victim = next(pid for pid, cmd in kids.items() if "--id 5 " in cmd)
        os.kill(victim, signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=30)
    assert launcher.returncode == 1
    assert f"robot 5 (pid {victim}) exited with code -9" in stderr
    assert not any(alive(p) for p in kids)
    summary = json.loads((out / "summary.json").read_text())
    assert "robot 5" in summary["error"] and summary["exit_codes"]["agents"][5] == -9
    assert any(r["agent"] == 5 for r in read_log(out / "log.msgpack").of_kind("lost"))


# faults and clocks need run.mode = "async" (paper_fig2 is lockstep)
@pytest.mark.parametrize("setting", ["faults.loss=0.1", "clocks.skew=0.05", "swarm.n=0"])
def test_launch_refuses_what_it_cannot_run_before_starting_anything(tmp_path, setting):
    out = tmp_path / "run"
    result = zenform("launch", str(FIG2), "--set", setting, "--out", str(out), timeout=60)
    assert result.returncode == 2
    assert setting.split("=")[0] in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_async_fig3_with_random_phases_forms_the_papers_rows(tmp_path):
    fig3 = ROOT / "experiments" / "configs" / "paper_fig3.toml"
    out = tmp_path / "run"
    result = zenform(
        "launch", str(fig3), "--set", 'run.mode="async"', "--set", 'clocks.phase="random"',
        "--out", str(out), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["formed"] and summary["rows"] == [10, 5] and summary["K"] == 10
    timing = list(read_log(out / "log.msgpack").of_kind("timing"))
    assert len({round(r["t"] % 0.1, 3) for r in timing}) > 5  # the robots sample apart


FAULTS = ROOT / "experiments" / "configs" / "faults"
FAST = ["--set", "run.speed=2.0"]  # simulated seconds per wall second: half the wall time


def launched(tmp_path: Path, config: str, *sets: str, name: str = "run") -> tuple[Path, dict]:
    out = tmp_path / name
    args = [a for s in sets for a in ("--set", s)]
    result = zenform("launch", str(FAULTS / config), *FAST, *args, "--out", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    return out, json.loads((out / "summary.json").read_text())


def link_decisions(out: Path) -> dict[tuple[int, int, int], list[int]]:
    by_link: dict[tuple[int, int, int], list[int]] = {}
    for r in read_log(out / "log.msgpack").of_kind("deliveries"):
        for s, rc, q, o in zip(r["sender"], r["receiver"], r["seq"], r["outcome"], strict=True):
            by_link.setdefault((s, rc, q), []).append(o)
    return by_link


def test_async_launch_forms_under_10_percent_loss_with_repeatable_decisions(tmp_path):
    out, summary = launched(tmp_path, "loss-10.toml")
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["messages"]["dropped"] > 0
    # A second launch of the same seed: its timing differs, so which (link, seq) pairs
    # come up differs a little, but each one that does gets the same decision.
    again, _ = launched(tmp_path, "loss-10.toml", "run.duration=15.0", name="again")
    first, second = link_decisions(out), link_decisions(again)
    common = set(first) & set(second)
    assert len(common) > 5000
    assert all(first[key] == second[key] for key in common)
    lost = sum(first[key][0] == 1 for key in common) / len(common)
    assert 0.07 < lost < 0.13


def test_async_launch_forms_with_skewed_jittered_clocks(tmp_path):
    out, summary = launched(tmp_path, "clock-skew.toml")
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    intervals: dict[int, list[float]] = {}
    for r in read_log(out / "log.msgpack").of_kind("timing"):
        intervals.setdefault(r["agent"], []).append(r["interval"])
    medians = [float(np.median(v)) for _, v in sorted(intervals.items())]
    assert max(medians) - min(medians) > 0.01  # periods differ by more than 10 % of T


def test_a_robot_killed_and_restarted_rejoins_and_the_swarm_forms(tmp_path):
    out, summary = launched(tmp_path, "crash-restart.toml")
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    actions = [(a["robot"], a["action"]) for a in summary["nemesis"]]
    assert actions == [(3, "kill"), (3, "restart")]
    assert summary["exit_codes"]["agents"] == [0] * 14  # the restarted robot 3 ended well
    lost = [r for r in read_log(out / "log.msgpack").of_kind("lost") if r["agent"] == 3]
    assert lost and 9.5 < lost[0]["t"] < 12.0
    starts = [r for r in read_log(out / "agent-3.msgpack").records if r["kind"] == "start"]
    assert len(starts) == 2  # two processes wrote robot 3's log
