"""Several robots per agent process: real launches and hosts over Zenoh on loopback.

`run.agents_per_process = 7` puts paper Fig. 2's 14 robots in two processes; each robot
is still its own agent with its own session and login (the hub's access control per
robot user stays on), and a process that dies takes exactly its robots.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from waiting import alive, wait_for

from zenform.experiments.errors import ConfigError
from zenform.experiments.run.config import config_from_dict
from zenform.experiments.run.fleet import child_processes
from zenform.experiments.run.nemesis import actions_of
from zenform.transport.session import free_port, loopback
from zenform.world.nemesis import Outage
from zenform.world.runlog import read_log

ROOT = Path(__file__).resolve().parent.parent
FAULTS = ROOT / "experiments" / "configs" / "faults"
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
ZENFORM = [sys.executable, "-m", "zenform.experiments.cli"]
HOSTED = ["--set", "run.agents_per_process=7", "--set", "run.speed=2.0"]
FIRST, SECOND = list(range(7)), list(range(7, 14))


def zenform(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*ZENFORM, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def lost_robots(out: Path) -> list[tuple[int, float]]:
    return [(r["agent"], r["t"]) for r in read_log(out / "log.msgpack").of_kind("lost")]


def start_pids(log: Path) -> list[int]:
    return [r["pid"] for r in read_log(log).records if r["kind"] == "start"]


def test_a_kill_takes_exactly_the_robots_of_its_process_and_the_swarm_still_forms(tmp_path):
    """crash-restart.toml kills robot 3 at 10 s: with 7 a process, robots 0-6 go and come.

    With the push (the default) the kill falls in stage two, and z_1 is among the seven
    (robot 6 in the event simulator): restarted, one takes site 1 where the lattice puts
    it, the others the vacant sites from it (docs/algorithm.md, "Holding a silent
    neighbour, and rejoining stage two").
    """
    out = tmp_path / "run"
    result = zenform(
        "launch", str(FAULTS / "crash-restart.toml"), *HOSTED, "--out", str(out), "--quiet"
    )
    assert result.returncode == 0, result.stderr + (out / "stderr.log").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["formed"] and summary["rows"] == [6, 6, 2]

    hosts = summary["processes"]["hosts"]
    assert [h["robots"] for h in hosts] == [FIRST, SECOND]
    by_robot = summary["processes"]["agents"]
    assert by_robot == [hosts[0]["pid"]] * 7 + [hosts[1]["pid"]] * 7
    assert summary["exit_codes"]["agents"] == [0] * 14
    actions = [(a["robot"], a["robots"], a["action"]) for a in summary["nemesis"]]
    assert actions == [(3, FIRST, "kill"), (3, FIRST, "restart")]
    assert summary["nemesis"][1]["pid"] == hosts[0]["pid"]  # the restarted process

    lost = lost_robots(out)
    assert sorted(robot for robot, _ in lost) == FIRST
    assert all(9.5 < t < 12.0 for _, t in lost)
    for robot in range(14):  # every robot's own log, written by the process that held it
        pids = start_pids(out / f"agent-{robot}.msgpack")
        assert pids[-1] == by_robot[robot]
        assert len(pids) == (2 if robot in FIRST else 1)

    # Each robot logged in as itself: a robot using another's session would be refused.
    refused = summary["security"]["refused"]
    assert refused["sessions"] == {} and refused["denied"] == 0
    # The robots' timing, in units of T and as a share of the deliveries
    lateness = summary["lateness"]
    assert 0.0 <= lateness["p50"] <= lateness["p99"] and lateness["steps"] > 14 * 100
    assert 0.0 <= summary["too_late"] <= 1.0 and summary["deliveries_timed"] > 1000


def test_a_host_process_that_dies_is_named_with_its_robots(tmp_path):
    out = tmp_path / "run"
    args = [*ZENFORM, "launch", str(FAULTS / "base-n14.toml"), *HOSTED, "--out", str(out)]
    launcher = subprocess.Popen(
        [*args, "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        timing = out / "log.msgpack"
        wait_for(
            lambda: timing.exists() and sum(1 for _ in read_log(timing).of_kind("timing")) > 42,
            90,
            "agents stepping",
        )
        kids = child_processes(launcher.pid)
        assert len(kids) == 3  # the world and two processes of 7 robots
        victim = next(pid for pid, cmd in kids.items() if "--id 7-13 " in cmd)
        os.kill(victim, signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(10)
    assert launcher.returncode == 1
    assert f"robots 7-13 (pid {victim}) exited with code -9" in stderr
    assert not any(alive(p) for p in kids)
    summary = json.loads((out / "summary.json").read_text())
    assert "robots 7-13" in summary["error"]
    assert summary["exit_codes"]["agents"][7:] == [-9] * 7
    assert {robot for robot, _ in lost_robots(out)} >= set(SECOND)


def test_several_agent_hosts_of_seven_robots_each_against_one_world(tmp_path):
    """The README's multi-host recipe on loopback, authenticated, 7 robots a process."""
    endpoint = loopback(free_port())
    out, robots = tmp_path / "run", tmp_path / "robots"
    credentials = tmp_path / "credentials.json"  # the world makes it
    world = subprocess.Popen(
        [*ZENFORM, "world", str(FAULTS / "base-n14.toml"), "--set", "run.speed=2.0",
         "--listen", endpoint, "--run", "hosts", "--out", str(out), "--quiet",
         "--credentials", str(credentials)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wait_for(credentials.exists, 60, "the world's credentials file")

    def host(ids: str) -> subprocess.Popen[str]:
        args = ["agent", "--run", "hosts", "--connect", endpoint, "--id", ids]
        args += ["--per-process", "7", "--log-dir", str(robots), "--credentials", str(credentials)]
        return subprocess.Popen(
            [*ZENFORM, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    hosts = [host("0-6"), host("7-13")]
    try:
        _, world_err = world.communicate(timeout=180)
        codes = [h.wait(30) for h in hosts]
    finally:
        for p in (world, *hosts):
            if p.poll() is None:
                p.kill()
                p.wait(10)
    assert world.returncode == 0, world_err
    assert codes == [0, 0], [h.stderr.read() for h in hosts if h.stderr]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["security"]["refused"]["denied"] == 0
    for robot in range(14):  # each host is one process holding its 7 robots
        host = hosts[0] if robot < 7 else hosts[1]
        assert start_pids(robots / f"agent-{robot}.msgpack") == [host.pid]


@pytest.mark.parametrize("k", ["0", "15"])
def test_agents_per_process_out_of_range_is_a_config_error(tmp_path, k):
    out = tmp_path / "run"
    result = zenform(
        "launch", str(FIG2), "--set", f"run.agents_per_process={k}", "--out", str(out),
        timeout=60,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip() == (
        f"zenform: {FIG2}: run.agents_per_process: expected int in [1, swarm.n = 14], got {k}"
    )
    assert not out.exists()


def test_overlapping_outages_of_one_process_are_a_config_error():
    events = [
        {"kind": "kill", "at": 5.0, "robots": [1], "restart_after": 5.0},
        {"kind": "pause", "at": 7.0, "robots": [13, 2], "duration": 1.0},
    ]
    data = {
        "swarm": {"n": 14},
        "run": {"mode": "async", "duration": 60.0, "agents_per_process": 7},
        "faults": {"events": events},
    }
    with pytest.raises(ConfigError, match=r"faults\.events\[1\]\.robots: overlapping"):
        config_from_dict(data, "x.toml")
    data["run"]["agents_per_process"] = 1  # one process per robot: robots 1 and 2 apart
    assert config_from_dict(data, "x.toml").faults.events[1].robots == (13, 2)
    events[1]["robots"] = [13]  # robot 13 is in the other process
    data["run"]["agents_per_process"] = 7
    assert config_from_dict(data, "x.toml").run.agents_per_process == 7


def test_per_process_below_one_exits_2_with_one_line():
    result = zenform(
        "agent", "--run", "x", "--id", "0-3", "--per-process", "0", "--insecure", timeout=30
    )
    assert result.returncode == 2
    assert result.stderr.strip() == "zenform: --per-process 0: expected an int >= 1"


def test_the_nemesis_acts_once_per_process_and_moment():
    """One event striking robots 2 and 5 (one process) is one kill and one restart."""
    outages = (
        Outage(5, "kill", 4.0, 9.0),
        Outage(2, "kill", 4.0, 9.0),
        Outage(9, "pause", 4.0, 6.0),
    )
    actions = actions_of(outages, lambda robot: robot // 7)
    assert [(a.t, a.process, a.act, a.robot) for a in actions] == [
        (4.0, 0, "kill", 2),
        (4.0, 1, "pause", 9),
        (6.0, 1, "resume", 9),
        (9.0, 0, "restart", 2),
    ]
