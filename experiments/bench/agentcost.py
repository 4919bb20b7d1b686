"""The agents' CPU per robot-step, in a live async run, for one process of k robots.

One agent process (`zenform agent --id 0-(k-1) --per-process k`: k robots, each its own
agent, session, login, token and log) runs against a real world (`zenform world`, the
broker and the Zenoh hub) of N robots; robots k..N-1 are stand-ins played by one more
process (`experiments.bench.worldcost`'s: a valid broadcast at each sample, no law), so
that every real robot has the neighbours it would have in a swarm of N (base-n30's
density, 0.37 robots a m²: ≈ 9 deliveries a period) while the machine's cores are not
taken by N - k more agents. The run is experiments/configs/faults/base-n30.toml (the
robust robot, random phases), n and area scaled, log on, usrpwd and access control.

Per run it prints, over a window from `WARMUP` s after the world's start to `TAIL` s
before its end:

* the agent process's CPU per robot-step, µs: all its threads, its Python (main)
  thread alone, and Zenoh's threads (by name), from /proc/<pid>/task/*/schedstat
  (nanoseconds on a CPU), over the steps its robots' broadcasts reached the world with
  in the window (the world log's `timing` records);
* the time its Python thread waited for a CPU (runnable, not running) per step: how
  much the machine starved it;
* its robots' steps over the periods of the window (1.0: it kept up) and their
  lateness p50 / p99 (× T);
* the world's and the stand-ins' cores, and the load average.

Each k runs `--repeats` times, interleaved with `--baseline REF` (a commit of this
repository, extracted with `git archive`, run with the same interpreter) if given; then
per k each tree's median and range and the ratio of medians. With `--profile DIR` the
agent process runs under cProfile timed by its thread's CPU clock (`time.thread_time`,
so time the process spent preempted is not charged), written to DIR; the profiler
inflates call-heavy code 2-3x: read it for where the time goes, not for the cost.

Run: `nice -n 19 .venv/bin/python experiments/bench/agentcost.py [--per-process 1 25 50]
[--n 100] [--repeats 3] [--duration 20] [--baseline REF] [--profile DIR] [--set KEY=VALUE]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from zenform.experiments.bench import tree_env
from zenform.experiments.bench.worldcost import (
    BASE,
    PROFILED,
    RUN,
    _line,
    extract,
    overrides,
    print_medians,
    role_swarm,
)
from zenform.experiments.run.config import load_config
from zenform.experiments.run.fleet import Access
from zenform.transport.security import Credentials, write_credentials
from zenform.transport.session import free_port, loopback
from zenform.world.runlog import LOG_NAME

ROOT = Path(__file__).resolve().parents[2]
EXTRA: list[str] = []
WARMUP = 4.0  # s after the world's start before the window opens (imports, first steps)
TAIL = 2.0  # s before the run's end when the window closes
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
QUIET = Path("/work/meas/QUIET")  # while it exists, another benchmark wants the machine
QUIET_POLL = 20.0  # s between looks at it


# --------------------------------------------------------------------------- /proc


def threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """Each live thread of `pid`: (name, ns on a CPU, ns runnable and waiting)."""
    out: dict[int, tuple[str, int, int]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            run, wait, _ = (task / "schedstat").read_text().split()
        except (OSError, ValueError):
            continue  # the thread ended meanwhile
        out[int(task.name)] = (name, int(run), int(wait))
    return out


def process_cpu(pid: int) -> float:
    """User + system CPU of a live process, all its threads, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def thread_group(name: str, tid: int, pid: int) -> str:
    """The group a thread's CPU is reported under: python, or Zenoh's by name."""
    if tid == pid:
        return "python"
    return re.sub(r"[-_]?\d+$", "", name) or name


def cpu_by_group(
    before: dict[int, tuple[str, int, int]], after: dict[int, tuple[str, int, int]], pid: int
) -> tuple[dict[str, float], float]:
    """CPU s per thread group between two snapshots, and the Python thread's wait, s.

    A thread that started in between counts from 0; one that ended is lost (Zenoh's
    threads live as long as the process).
    """
    groups: dict[str, float] = collections.defaultdict(float)
    wait = 0.0
    for tid, (name, run, waited) in after.items():
        _, run0, wait0 = before.get(tid, (name, 0, 0))
        groups[thread_group(name, tid, pid)] += (run - run0) / 1e9
        if tid == pid:
            wait = (waited - wait0) / 1e9
    return dict(groups), wait


# --------------------------------------------------------------------------- one run


def robot_steps(log: Path, k: int, t0: float, t1: float) -> tuple[int, list[float]]:
    """Steps of robots 0..k-1 sampled in [t0, t1) (simulated s), and their lateness, s."""
    steps, lateness = 0, []
    with open(log, "rb") as f:
        for record in msgpack.Unpacker(f, raw=False, strict_map_key=False):
            if (
                isinstance(record, dict)
                and record.get("kind") == "timing"
                and record["agent"] < k
                and t0 <= record["t"] < t1
            ):
                steps += 1
                lateness.append(float(record["lateness"]))
    return steps, lateness


def measure(
    tree: Path, n: int, k: int, duration: float, workdir: Path, profile: Path | None
) -> dict[str, Any]:
    """One run: the agent process of robots 0..k-1 of `tree` against the world and stand-ins."""
    endpoint = loopback(free_port())
    sets = [*overrides(n, duration, "random"), "run.decisions_every=1", *EXTRA]
    access = Access(workdir / "credentials.json")
    out = workdir / f"run-{tree.name}-k{k}"
    env = tree_env(tree)
    world_cmd = [sys.executable, "-m", "zenform.experiments.cli", "world", str(BASE), "--listen",
                 endpoint, "--run", RUN, "--out", str(out), "--quiet", *access.argv()]  # fmt: skip
    for s in sets:
        world_cmd += ["--set", s]
    agent_cmd = [sys.executable, "-m", "zenform.experiments.cli"]
    if profile is not None:
        profile.mkdir(parents=True, exist_ok=True)
        agent_cmd = [sys.executable, "-c", PROFILED, str(profile / f"agent-{tree.name}-k{k}.prof")]
    agent_cmd += ["agent", "--run", RUN, "--id", f"0-{k - 1}" if k > 1 else "0",
                  "--per-process", str(k), "--connect", endpoint,
                  "--log-dir", str(out / "agents"), *access.argv()]  # fmt: skip
    world = subprocess.Popen(
        world_cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, cwd=tree, env=env
    )
    swarm = agent = None
    try:
        _line(world, "zenform-world ready", 120.0)
        agent = subprocess.Popen(agent_cmd, stdin=subprocess.DEVNULL, cwd=tree, env=env)
        swarm_cmd = [sys.executable, __file__, "--role", "swarm", "--endpoint", endpoint,
                     "--workdir", str(workdir), "--first", str(k)] + [
                     f"--set={s}" for s in sets]  # fmt: skip
        swarm = subprocess.Popen(
            swarm_cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        wall0 = float(_line(swarm, "started", 300.0).split()[1])
        time.sleep(max(0.0, wall0 + WARMUP - time.time()))
        a0, t0 = threads(agent.pid), time.time()
        w0, s0 = process_cpu(world.pid), process_cpu(swarm.pid)
        time.sleep(max(0.0, wall0 + duration - TAIL - time.time()))
        a1, t1 = threads(agent.pid), time.time()
        w1, s1 = process_cpu(world.pid), process_cpu(swarm.pid)
        _line(swarm, "done", TAIL + 60.0)
        agent.wait(60.0)
        swarm.wait(60.0)
        world.wait(120.0)
    finally:
        for p in (agent, swarm, world):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    T = load_config(BASE, sets).params.T
    steps, lateness = robot_steps(out / LOG_NAME, k, t0 - wall0, t1 - wall0)
    groups, wait = cpu_by_group(a0, a1, agent.pid)
    per_step = 1e6 / max(1, steps)
    zenoh = sum(v for g, v in groups.items() if g != "python")
    late = np.percentile(lateness, [50, 99]) / T if lateness else (np.nan, np.nan)
    return {
        "tree": tree.name,
        "k": k,
        "cpu_us": (groups.get("python", 0.0) + zenoh) * per_step,
        "python_us": groups.get("python", 0.0) * per_step,
        "zenoh_us": zenoh * per_step,
        "wait_us": wait * per_step,
        "kept_up": steps / (k * (t1 - t0) / T),
        "late_p50": float(late[0]),
        "late_p99": float(late[1]),
        "world_cores": (w1 - w0) / (t1 - t0),
        "swarm_cores": (s1 - s0) / (t1 - t0),
        "threads": {g: v * per_step for g, v in sorted(groups.items())},
    }


FIGURES = (  # (key, heading, format)
    ("cpu_us", "agent µs/robot-step", ".0f"),
    ("python_us", "Python thread", ".0f"),
    ("zenoh_us", "Zenoh threads", ".0f"),
    ("wait_us", "Python waited", ".0f"),
    ("kept_up", "steps/periods", ".3f"),
    ("late_p50", "lateness p50 ×T", ".3f"),
    ("late_p99", "p99 ×T", ".3f"),
    ("world_cores", "world cores", ".2f"),
    ("swarm_cores", "stand-ins cores", ".2f"),
)


def wait_for_quiet() -> None:
    """Start no run while `QUIET` exists (a shared machine's timing benchmark)."""
    while QUIET.exists():
        print(f"{QUIET} exists: waiting", flush=True)
        time.sleep(QUIET_POLL)


def main(args: argparse.Namespace) -> None:
    """Every k, every repeat, each tree in turn; then medians, ranges and ratios."""
    print(f"{os.cpu_count()} cores; load average at start "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="agentcost-") as tmp:
        work = Path(tmp)
        trees = [ROOT]
        if args.baseline:
            trees.insert(0, extract(args.baseline, work / f"baseline-{args.baseline[:10]}"))
        write_credentials(work / "credentials.json", Credentials.fresh(args.n))
        for k in args.per_process:
            rows: dict[str, list[dict[str, Any]]] = {t.name: [] for t in trees}
            for r in range(args.repeats):
                for tree in trees:
                    wait_for_quiet()
                    row = measure(tree, args.n, k, args.duration, work, args.profile)
                    rows[tree.name].append(row)
                    load = os.getloadavg()[0]
                    print(f"k = {k} repeat {r + 1} {tree.name}: " + ", ".join(
                        f"{h} {row[key]:{f}}" for key, h, f in FIGURES) + f" (load {load:.2f})",
                        flush=True)  # fmt: skip
                    print("    threads µs/robot-step: " + ", ".join(
                        f"{g} {v:.0f}" for g, v in row["threads"].items()), flush=True)  # fmt: skip
            print(f"k = {k} of N = {args.n}, {args.duration:g} s, median [range] "
                  f"of {args.repeats}:")  # fmt: skip
            medians = print_medians(rows, FIGURES)
            if len(trees) == 2:
                a, b = (t.name for t in trees)
                print(f"  agent CPU per robot-step, {b} / {a}: {medians[b] / medians[a]:.2f}")
    print(f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=("swarm",), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--first", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="a config override for every run")  # fmt: skip
    parser.add_argument("--per-process", type=int, nargs="+", default=[1, 25, 50], metavar="K")
    parser.add_argument("--n", type=int, default=100, help="robots in the run (>= every K)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    parser.add_argument("--baseline", metavar="REF", help="a commit to compare against")
    parser.add_argument("--profile", type=Path, metavar="DIR", help="cProfile the agent process")
    args = parser.parse_args()
    if args.role == "swarm":
        asyncio.run(role_swarm(args.endpoint, args.overrides, args.workdir, args.first))
        return
    if any(k < 1 or k > args.n for k in args.per_process):
        parser.error(f"--per-process: every K must be in 1..{args.n}")
    if args.duration <= WARMUP + TAIL + 2:
        parser.error(f"--duration: more than {WARMUP + TAIL + 2:g} s")
    EXTRA.extend(args.overrides)  # e.g. --set 'run.engine="reference"'
    main(args)


if __name__ == "__main__":
    _cli()
