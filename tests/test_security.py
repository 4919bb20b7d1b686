"""Security end to end: real processes, real Zenoh sessions on loopback (docs/security.md)."""

import json
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

from waiting import alive, wait_for

from zenform.experiments.run.fleet import child_processes
from zenform.transport.session import free_port
from zenform.world.broker import RATE_SLACK
from zenform.world.runlog import read_log

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "experiments" / "configs" / "faults" / "base-n14.toml"
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
ZENFORM = [sys.executable, "-m", "zenform.experiments.cli"]
STOP_DEADLINE = 5.0  # s: every child gone once the launcher is
SPEED = 2.0  # simulated s per wall s
FAST = ["--set", f"run.speed={SPEED}"]
T = 0.1  # s, base-n14's period
FLOOD_SECONDS = 2.0


def timing_records(path: Path) -> int:
    if not path.exists():
        return 0
    return sum(1 for _ in read_log(path).of_kind("timing"))


def start_launch(out: Path, *extra: str) -> subprocess.Popen:
    args = [*ZENFORM, "launch", str(BASE), *FAST, "--out", str(out), "--quiet", *extra]
    return subprocess.Popen(
        args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def wait_stepping(out: Path, launcher: subprocess.Popen) -> dict:
    def stepping() -> bool:
        if launcher.poll() is not None:
            raise AssertionError(launcher.communicate()[1])
        return timing_records(out / "log.msgpack") > 14 * 3

    wait_for(stepping, 60, "agents stepping")
    return json.loads((out / "launch.json").read_text())


def intruder(where: dict, target: int, *login: str) -> dict:
    argv = [sys.executable, str(ROOT / "tests" / "intruder.py"), where["endpoint"], where["run"]]
    result = subprocess.run(
        [*argv, str(target), *login], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])  # Zenoh logs to stdout too


def test_outsiders_robots_and_the_observer_are_held_to_their_rights_and_the_swarm_forms(
    tmp_path,
):
    out = tmp_path / "run"
    # The run must outlast the attacks below (about 20 s of wall time): the conveyor's
    # fold (formed at about 39 s, 19.5 s of wall time at SPEED), not the direct fold's
    # 25 s, after which the launch stops and the fuzzer finds no hub.
    launcher = start_launch(out, "--set", "run.duration=150.0", "--set", 'agent.fold="paper"')
    flooder = None
    try:
        where = wait_stepping(out, launcher)
        # Robot 0's credentials: garbage on its broadcast key as fast as the hub takes it,
        # while the intruders below try their worst.
        flooder = subprocess.Popen(
            [sys.executable, str(ROOT / "tests" / "flooder.py"), where["endpoint"], where["run"],
             where["credentials"], "robot-0", "0", str(FLOOD_SECONDS)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert "password" not in (out / "launch.json").read_text()
        credentials = out / "credentials.json"
        assert where["credentials"] == str(credentials)
        assert credentials.stat().st_mode & 0o777 == 0o600
        # Nothing secret on any child's command line.
        secrets = set(json.loads(credentials.read_text())["users"].values())
        cmdlines = child_processes(launcher.pid).values()
        assert len(cmdlines) == 15 and not any(s in c for s in secrets for c in cmdlines)

        nobody = intruder(where, 5)
        assert not nobody["connected"] and "needs credentials" in nobody["error"]
        wrong = intruder(where, 5, str(credentials), "robot-3", "not-the-password")
        assert not wrong["connected"] and "wrong password" in wrong["error"]
        # Robot 3's own credentials against robot 5: forged broadcast, command, pose, stop.
        robot = intruder(where, 5, str(credentials), "robot-3")
        assert robot["connected"] and robot["sent"] > 100
        assert robot["heard_target"] == 0 and robot["setup_replies"] == 0
        assert all("/world/3/" in k or k.endswith("/control") for k in robot["keys"])
        # The observer reads everything and can stop nothing.
        observer = intruder(where, 5, str(credentials), "observer")
        assert observer["connected"] and observer["heard_target"] > 0
        # The fuzz test of every key, as the authenticated robot 0.
        fuzzer = subprocess.run(
            [sys.executable, str(ROOT / "tests" / "fuzzer.py"), where["endpoint"], where["run"],
             "14", str(credentials), "robot-0"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert fuzzer.returncode == 0, fuzzer.stderr
        assert int(fuzzer.stdout) > 500
        flooded, flood_errors = flooder.communicate(timeout=60)
        assert flooder.returncode == 0, flood_errors
        flood = json.loads(flooded.strip().splitlines()[-1])
        assert flood["sent"] > 1000
        _, stderr = launcher.communicate(timeout=240)
    finally:
        for process in (flooder, launcher):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(10)
    assert launcher.returncode == 0, stderr + (out / "stderr.log").read_text()
    assert not credentials.exists()  # per run: removed at the end
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_codes"] == {"world": 0, "agents": [0] * 14}
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["stop_reason"] == "formed"
    security = summary["security"]
    assert security["auth"] == "usrpwd" and security["access_control"] and not security["tls"]
    refused = security["refused"]
    assert refused["sessions"].get("invalid_password", 0) >= 1
    assert refused["sessions"].get("no_credentials", 0) >= 1
    by_user = refused["denied_by_user"]
    # Every forged put reached the hub and was dropped there (pose, broadcast, command,
    # stop): by access control, or first by the hub's rate limit on robot keys; and so was
    # every put of the flood but the few a second the hub lets a robot's session send.
    assert by_user.get("robot-3", 0) > 0 and by_user.get("observer", 0) > 0
    dropped = refused["denied_by_kind"].get("put (ingress)", 0) + refused["rate_limited"]
    flood_let_through = RATE_SLACK * SPEED / T * flood["seconds"] + 1
    assert dropped >= robot["sent"] + observer["sent"] + flood["sent"] - flood_let_through
    assert refused["denied_by_kind"].get("query (ingress)", 0) >= 2  # their setup/5 queries
    # What robot 0's credentials could still reach, the world's codec rejected.
    rejected = summary["messages"]["rejected"]
    for reason in ("malformed", "type", "nonfinite", "range", "oversize", "schema",
                   "id_mismatch"):  # fmt: skip
        assert rejected.get(reason, 0) > 0, (reason, rejected)


def test_kill_9_of_the_launcher_ends_every_child_within_5_s_with_the_log_complete(tmp_path):
    out = tmp_path / "run"
    launcher = start_launch(out)
    try:
        wait_stepping(out, launcher)
        kids = child_processes(launcher.pid)
        assert len(kids) == 15
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait(10)
        wait_for(lambda: not any(alive(p) for p in kids), STOP_DEADLINE, "every child to exit")
    finally:
        if launcher.poll() is None:
            launcher.kill()
    log = read_log(out / "log.msgpack")
    assert log.complete
    (end,) = log.of_kind("end")
    assert end["reason"] == "orphaned"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "orphaned"
    for robot in range(14):
        records = read_log(out / f"agent-{robot}.msgpack").records
        kinds = [r["kind"] for r in records]
        # Whichever saw the launcher go first: the robot itself, or the world, whose stop
        # says why; or the robot lost the world (failsafe).
        told = any(r["kind"] == "stop" and r.get("reason") == "orphaned" for r in records)
        assert kinds[-1] == "end" and ("orphaned" in kinds or "failsafe" in kinds or told), records


def test_insecure_says_so_and_an_outsiders_stop_makes_the_launcher_fail_naming_why(tmp_path):
    out = tmp_path / "run"
    launcher = start_launch(out, "--insecure")
    try:
        where = wait_stepping(out, launcher)
        assert "credentials" not in where
        stranger = intruder(where, 5)
        assert stranger["connected"] and stranger["heard"] > 0  # no credentials needed
        _, stderr = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(10)
    assert "--insecure: authentication and access control are OFF" in stderr
    assert launcher.returncode == 1
    assert "every robot left the run" in stderr and "stop 'intruder' x14" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["security"]["insecure"] and summary["security"]["auth"] == "none"
    assert summary["stop_reason"] == "error" and not summary["formed"]


def test_insecure_is_refused_on_an_endpoint_other_hosts_can_reach(tmp_path):
    port = free_port()
    for args in (
        ["world", str(BASE), "--listen", f"tcp/0.0.0.0:{port}", "--insecure"],
        ["agent", "--run", "x", "--id", "0", "--connect", f"tcp/10.1.2.3:{port}", "--insecure"],
    ):
        result = subprocess.run(
            [*ZENFORM, *args, "--out", str(tmp_path / "w")] if args[0] == "world"
            else [*ZENFORM, *args],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert "--allow-insecure-network" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    # Without --insecure nor credentials, a world or an agent does not start either.
    result = subprocess.run(
        [*ZENFORM, "agent", "--run", "x", "--id", "0"], cwd=ROOT, capture_output=True,
        text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2 and "--credentials" in result.stderr


def readme_commands(section: str) -> list[str]:
    """The indented commands of a README section, as written."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    body = text.split(f"### {section}\n", 1)[1].split("\n### ", 1)[0]
    return [line.strip() for line in body.splitlines() if line.startswith("    zenform ")]


def test_the_readme_two_host_recipe_with_tls_runs_on_loopback(tmp_path):
    commands = readme_commands("Two hosts with TLS")
    assert [c.split()[1] for c in commands] == ["certs", "world", "agent", "agent"]
    port = str(free_port())

    def argv(command: str) -> list[str]:
        command = command.replace("WORLD-HOST", "localhost").replace("7447", port)
        return [*ZENFORM, *shlex.split(command)[1:]]

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    certs = subprocess.run(argv(commands[0]), cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=60)  # fmt: skip
    assert certs.returncode == 0, certs.stderr
    config = tmp_path / "experiments" / "configs"
    config.mkdir(parents=True)
    (config / "paper_fig2.toml").write_text((ROOT / "experiments" / "configs" /
                                             "paper_fig2.toml").read_text())  # fmt: skip
    world = subprocess.Popen(
        [*argv(commands[1]), "--quiet"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    procs = [world]
    try:
        wait_for(lambda: (tmp_path / "certs" / "credentials.json").exists(), 60, "credentials")
        for command in commands[2:]:
            procs.append(subprocess.Popen(
                argv(command), cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True,
            ))  # fmt: skip
        _, world_err = world.communicate(timeout=180)
        codes = [p.wait(30) for p in procs[1:]]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert world.returncode == 0, world_err + "".join(p.stderr.read() for p in procs[1:])
    assert codes == [0, 0]
    summary = json.loads((tmp_path / "runs" / "fig2" / "summary.json").read_text())
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["security"]["tls"] and summary["security"]["auth"] == "usrpwd"
    logs = sorted((tmp_path / "runs" / "fig2-robots").glob("agent-*.msgpack"))
    assert len(logs) == 7  # the log directory that did not exist was made
    assert re.search(r"tls/", commands[1]) and re.search(r"tls/", commands[2])


def test_launch_with_tls_runs_a_short_run_over_mutual_tls_on_loopback(tmp_path):
    certs = tmp_path / "certs"
    made = subprocess.run([*ZENFORM, "certs", str(certs), "--n", "14"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert made.returncode == 0, made.stderr
    out = tmp_path / "run"
    result = subprocess.run(
        [*ZENFORM, "launch", str(FIG2), "--tls", str(certs), "--out", str(out), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["security"]["tls"] and summary["security"]["auth"] == "usrpwd"
    assert json.loads((out / "launch.json").read_text())["endpoint"].startswith("tls/127.0.0.1:")
    assert not (out / "credentials.json").exists()


def test_launch_refuses_certificates_it_cannot_use_in_one_line_before_starting(tmp_path):
    few = tmp_path / "few"  # robots 0..4 only: the launch needs 0..13
    elsewhere = tmp_path / "elsewhere"  # the world's certificate names another host only
    for directory, extra in ((few, ["--n", "5"]), (elsewhere, ["--n", "14", "--host", "w1"])):
        made = subprocess.run([*ZENFORM, "certs", str(directory), *extra], cwd=ROOT,
                              capture_output=True, text=True, timeout=60)  # fmt: skip
        assert made.returncode == 0, made.stderr
    for directory, message in (
        (tmp_path / "none", "no such directory"),
        (few, "no robot-5.pem"),
        (elsewhere, "does not name 127.0.0.1"),
    ):
        out = tmp_path / f"run-{directory.name}"
        result = subprocess.run(
            [*ZENFORM, "launch", str(FIG2), "--tls", str(directory), "--out", str(out)],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
        assert not out.exists()
