"""A flooding robot: do the other robots keep their timing (issue 12, point 6)?

Launches `experiments/configs/faults/base-n14.toml` (async, fault-free, authenticated as
every launch is) for `--duration` simulated seconds, three ways, `--repeats` times each
in turn:

* none: no flood;
* flood: a process logged in with robot 0's credentials publishes valid broadcasts of
  robot 0 at 10 x its rate (100 a second), besides the real robot 0;
* garbage: the same process publishes 64 random bytes on robot 0's broadcast key as
  fast as Zenoh takes them;
* garbage-nice: the same garbage from a flooder under ``nice -n 19``: it gets only the
  CPU the run's own processes leave, so what is left of the others' lateness is the
  hub's cost of what it still sends, apart from the flooder's own use of the cores;
* garbage-capped: the same garbage from a flooder held to `CAP_CORES` of CPU by a cgroup
  (``cpu.cfs_quota_us``; needs a writable cgroup, i.e. root: skipped otherwise);
* none-pinned and garbage-pinned: the threat as it is across hosts, where a flooder on
  another machine does not share the robots' CPU. The launcher, the world and every
  robot are pinned to core `RUN_CORE` (``os.sched_setaffinity``, inherited by every
  child and thread), and in garbage-pinned the flooder to core `FLOOD_CORE`: the only
  difference between the two is the hub's cost of what the flooder sends (needs 2
  cores: skipped otherwise).

Per run, over simulated t >= `MEASURE_FROM` (the flood is on by then): robots 1..13's
control-loop lateness (p50 and p99, as a fraction of T, from the world's timing
records), their late arrivals (the share of deliveries that came after the sample that
needed them, from their own logs), the world's `rate` rejections, the puts the hub's
downsampling dropped a second, and the CPU (in cores, from /proc) of the world process
and of the flooder while it ran. It prints each scenario's median and range over the
runs, and the load average (the machine is shared).

Run: `.venv/bin/python experiments/bench/flood.py [--repeats R] [--duration S]
[--scenarios none flood garbage garbage-nice garbage-capped none-pinned garbage-pinned]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from zenform.agents.wire import STATE
from zenform.experiments.run.fleet import child_processes
from zenform.transport.bridge import open_bridge
from zenform.transport.codec import StateMsg
from zenform.transport.keys import Keys
from zenform.transport.security import read_credentials, robot_user
from zenform.transport.session import Security, client
from zenform.world.runlog import read_log

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "experiments" / "configs" / "faults" / "base-n14.toml"
SHARED = (6, 0.3, 1.2, 1, 0, 1, False, False, False, 0, (1.5, 0.0, 2), None)
T = 0.1  # s, the config's period
FLOOD_FACTOR = 10  # x a robot's rate
MEASURE_FROM = 5.0  # simulated s
SCENARIOS = ("none", "flood", "garbage", "garbage-nice", "garbage-capped", "none-pinned",
             "garbage-pinned")  # fmt: skip
RUN_CORE = 0  # the pinned scenarios' core for the launcher, the world and the robots
FLOOD_CORE = 1  # and for the flooder
START_TIMEOUT = 90.0  # wall s for the robots to step
NICE = 19  # the garbage-nice flooder's niceness: the lowest priority
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
CAP_CORES = 0.1  # the garbage-capped flooder's CPU
CGROUP_V1 = Path("/sys/fs/cgroup/cpu")  # where a cpu cgroup can be made (cgroup v1)
CGROUP_PERIOD_US = 100_000


async def role_flood(endpoint: str, run: str, credentials: Path, kind: str) -> None:
    """Publish robot 0's broadcasts at 10 x its rate, or garbage at full speed, forever."""
    keys = Keys(run)
    login = read_credentials(credentials).login(robot_user(0))
    rng = random.Random(1)
    async with open_bridge(client(endpoint, security=Security(login=login))) as bridge:
        pub = bridge.publisher(keys.broadcast(0), drop=True)
        print("flooding", flush=True)
        seq = 10**6
        while True:
            if kind == "flood":
                seq += 1
                pub.put(STATE.encode(StateMsg(0, seq, seq * 1e-3, 0.0, 0.0, 0.0, 0.0,
                                                    SHARED)))  # fmt: skip
                await asyncio.sleep(T / FLOOD_FACTOR)
            else:
                for _ in range(256):
                    pub.put(rng.randbytes(64))
                await asyncio.sleep(0)


def one_run(kind: str, duration: float, out: Path) -> dict[str, float]:
    """One launch under `kind`; its figures."""
    args = [sys.executable, "-m", "zenform.experiments.cli", "launch", str(CONFIG),
            "--out", str(out),
            "--quiet", "--set", f"run.duration={duration}", "--set",
            "run.stop_when_formed=false"]  # fmt: skip
    pinned = kind.endswith("-pinned")
    launcher = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL,
                                preexec_fn=_pin(RUN_CORE) if pinned else None)  # fmt: skip
    flooder = None
    cgroup: Path | None = None
    cpu: dict[str, float] = {}
    try:
        deadline = time.monotonic() + START_TIMEOUT
        while not _stepping(out):
            if time.monotonic() > deadline or launcher.poll() is not None:
                raise RuntimeError(f"the launch in {out} did not step")
            time.sleep(0.2)
        world = next(pid for pid, cmd in child_processes(launcher.pid).items() if " world " in cmd)
        started = (time.monotonic(), _cpu_seconds(world))
        if not kind.startswith("none"):
            where = json.loads((out / "launch.json").read_text())
            nice = ["nice", "-n", str(NICE)] if kind.endswith("-nice") else []
            role = kind.split("-")[0]
            flooder = subprocess.Popen(
                [*nice, sys.executable, __file__, "--role", role,
                 "--endpoint", where["endpoint"], "--run", where["run"],
                 "--credentials", where["credentials"]],
                cwd=ROOT, stdout=subprocess.PIPE, text=True,
                preexec_fn=_pin(FLOOD_CORE) if pinned else None,
            )  # fmt: skip
            if kind.endswith("-capped"):
                cgroup = _cap(flooder.pid, out.name)
        if pinned:
            _check_pinned(launcher.pid, flooder)
        cpu = _cpu_while(launcher, world, flooder, started, duration * 3 + 60)
    finally:
        for p in (flooder, launcher):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
        if cgroup is not None:
            cgroup.rmdir()
    return _figures(out) | cpu


def _pin(core: int) -> Callable[[], None]:
    """A `preexec_fn` that pins the child (and all it starts) to `core`."""
    return lambda: os.sched_setaffinity(0, {core})


def _check_pinned(launcher: int, flooder: subprocess.Popen[str] | None) -> None:
    """Fail unless every thread of the run and of the flooder runs where it was pinned."""
    where = {pid: (cmd, RUN_CORE) for pid, cmd in child_processes(launcher).items()}
    where[launcher] = ("the launcher", RUN_CORE)
    if flooder is not None:
        where[flooder.pid] = ("the flooder", FLOOD_CORE)
    for pid, (name, core) in where.items():
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                got = os.sched_getaffinity(int(task.name))
            except ProcessLookupError:  # the thread ended meanwhile
                continue
            if got != {core}:
                raise RuntimeError(f"{name}: thread {task.name} may run on cores {got}")


def can_pin() -> bool:
    """Whether this machine has the two cores the pinned scenarios need."""
    return {RUN_CORE, FLOOD_CORE} <= os.sched_getaffinity(0)


def can_cap() -> bool:
    """Whether this process may make a cpu cgroup (cgroup v1, root)."""
    return (CGROUP_V1 / "cpu.cfs_quota_us").exists() and os.access(CGROUP_V1, os.W_OK)


def _cap(pid: int, name: str) -> Path:
    """Hold process `pid` (and the threads it starts) to `CAP_CORES` of CPU; the cgroup."""
    cgroup = CGROUP_V1 / f"zenform-flood-{os.getpid()}-{name}"
    cgroup.mkdir()
    (cgroup / "cpu.cfs_period_us").write_text(str(CGROUP_PERIOD_US))
    (cgroup / "cpu.cfs_quota_us").write_text(str(int(CAP_CORES * CGROUP_PERIOD_US)))
    (cgroup / "cgroup.procs").write_text(str(pid))
    return cgroup


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of `pid` so far (0 once it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0.0
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def _cpu_while(
    launcher: subprocess.Popen[bytes],
    world: int,
    flooder: subprocess.Popen[str] | None,
    started: tuple[float, float],
    timeout: float,
) -> dict[str, float]:
    """Wait for the launch; the world's and the flooder's CPU (cores) until the run's end.

    Sampled every half second, the last sample before the world exits counts: /proc
    forgets a process's CPU once it is gone.
    """
    t0, world0 = started
    last = (t0, world0, 0.0)
    deadline = t0 + timeout
    while launcher.poll() is None and time.monotonic() < deadline:
        sample = (time.monotonic(), _cpu_seconds(world), 0.0)
        if flooder is not None:
            sample = (*sample[:2], _cpu_seconds(flooder.pid))
        if sample[1] > 0.0:
            last = sample
        time.sleep(0.5)
    wall = max(1e-9, last[0] - t0)
    return {"world_cpu": (last[1] - world0) / wall, "flooder_cpu": last[2] / wall,
            "flood_wall": wall}  # fmt: skip


def _stepping(out: Path) -> bool:
    log = out / "log.msgpack"
    return log.exists() and any(True for _ in read_log(log).of_kind("timing"))


def _figures(out: Path) -> dict[str, float]:
    log = read_log(out / "log.msgpack")
    late = np.array([r["lateness"] for r in log.of_kind("timing")
                     if r["agent"] != 0 and r["t"] >= MEASURE_FROM]) / T  # fmt: skip
    arrivals = too_late = 0
    for robot in range(1, 14):
        for record in read_log(out / f"agent-{robot}.msgpack").records:
            if record.get("kind") == "end":
                arrivals += record.get("arrivals", 0)
                too_late += record.get("late_arrivals", 0)
    summary = json.loads((out / "summary.json").read_text())
    refused = (summary.get("security") or {}).get("refused") or {}
    return {
        "p50": float(np.percentile(late, 50)),
        "p99": float(np.percentile(late, 99)),
        "late_share": too_late / max(1, arrivals),
        "rate_dropped": float(summary["messages"]["rejected"].get("rate", 0)),
        "malformed": float(summary["messages"]["rejected"].get("malformed", 0)),
        "hub_dropped": float(refused.get("rate_limited", 0)),
    }


def main(repeats: int, duration: float, scenarios: list[str]) -> None:
    """Every scenario `repeats` times, in turn; medians and ranges."""
    if "garbage-capped" in scenarios and not can_cap():
        print(f"garbage-capped: skipped, {CGROUP_V1} is not writable (needs root, cgroup v1)")
        scenarios = [k for k in scenarios if k != "garbage-capped"]
    if any(k.endswith("-pinned") for k in scenarios) and not can_pin():
        print(f"none-pinned, garbage-pinned: skipped, cores {RUN_CORE} and {FLOOD_CORE} "
              "are not both available")  # fmt: skip
        scenarios = [k for k in scenarios if not k.endswith("-pinned")]
    results: dict[str, list[dict[str, float]]] = {k: [] for k in scenarios}
    print(f"{os.cpu_count()} cores; load average at start {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for kind in scenarios:
                got = one_run(kind, duration, Path(tmp) / f"{kind}-{r}")
                got["hub_drops_per_s"] = got.pop("hub_dropped") / got.pop("flood_wall")
                results[kind].append(got)
                print(f"repeat {r + 1} {kind:8s}: " + ", ".join(
                    f"{k} {v:.4g}" for k, v in got.items()), flush=True)  # fmt: skip
    print(f"load average at the end {os.getloadavg()}")
    for kind, runs in results.items():
        cells = []
        for name in ("p50", "p99", "late_share", "rate_dropped", "hub_drops_per_s",
                     "world_cpu", "flooder_cpu"):  # fmt: skip
            values = [run[name] for run in runs]
            cells.append(f"{name} {statistics.median(values):.4g} "
                         f"[{min(values):.4g}, {max(values):.4g}]")  # fmt: skip
        print(f"{kind:8s} (robots 1-13, lateness in T): " + "; ".join(cells))


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=("flood", "garbage"))
    parser.add_argument("--endpoint")
    parser.add_argument("--run")
    parser.add_argument("--credentials", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=25.0)
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    args = parser.parse_args()
    if args.role is not None:
        asyncio.run(role_flood(args.endpoint, args.run, args.credentials, args.role))
    else:
        main(args.repeats, args.duration, args.scenarios)


if __name__ == "__main__":
    _cli()
