"""The world's CPU per robot and period, in a live async run, for two versions of the code.

The world (`zenform world`, the broker and the Zenoh hub) serves N robots that are
played by one process of stand-ins (`--role swarm`): each robot its own Zenoh session,
logged in as itself (usrpwd and access control, as every launch), its own liveliness
token, and at each of its samples (the run's clocks, random phases by default) one
valid broadcast on its key, holding a small constant velocity; it takes its
deliveries at its samples, as an agent does. The stand-ins run no law, so the
machine's cores go to the world and its figure does not depend on whether N agents
could keep up here (at N = 300 they could not: ≈ 1 ms of CPU each a period).

The run is experiments/configs/faults/base-n30.toml with n scaled and the area scaled
to keep its density (30 robots on 81 m², 0.37 a m²), log on, `run.duration` seconds.

For each size and repeat, the world of each tree runs in turn (interleaved, so that
the load is shared alike): `--baseline REF` is a commit of this repository (extracted
with `git archive` into a temporary directory, run with the same interpreter), the
other the working tree. It prints, per run:

* world CPU per robot-period, µs: the world process's CPU (all threads, /proc) from
  the start of the run to its end, over N x the periods that elapsed; and the same
  for its Python thread alone (the main thread: the broker's loop);
* ticks: the share of (robot, sample) pairs whose tick (pose + deliveries) reached
  the robot before its sample, and the deliveries a robot got a period: whether the
  world kept up (a world that falls behind is cheap per period because it does less);

then, per size, each tree's median and range and the ratio of medians, and the
load average. With `--profile DIR` every world runs under cProfile, its profile
written to DIR (CPU figures of profiled runs are inflated by the profiler: read
them for where the time goes, not for the cost).

Run: `nice -n 19 .venv/bin/python experiments/bench/worldcost.py [--sizes 100 300]
[--repeats 3] [--duration 20] [--baseline REF] [--phases random|aligned] [--profile DIR]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import heapq
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from zenform.agents.wire import STATE
from zenform.experiments.bench import tree_env
from zenform.experiments.run.config import load_config
from zenform.experiments.run.fleet import Access
from zenform.experiments.run.scenario import clocks_of
from zenform.experiments.run.simulate import initial_conditions
from zenform.transport import codec
from zenform.transport.bridge import open_bridge
from zenform.transport.codec import StateMsg
from zenform.transport.keys import Keys
from zenform.transport.security import Credentials, read_credentials, robot_user, write_credentials
from zenform.transport.session import Security, client, free_port, loopback

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "experiments" / "configs" / "faults" / "base-n30.toml"
DENSITY = 30 / 81.0  # robots per m², as in base-n30
RUN = "worldcost"
DRIFT = 0.05  # m/s: each stand-in's constant velocity, in a direction of its own
SHARED = (10, 0.3, 1.2, 1, 0, 1, False, False, False, 0, None, None)
TIMEOUT = 120.0  # wall s beyond the run's duration before the bench gives up on a run
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
# `zenform ARGS` under cProfile, timed by the thread's own CPU clock: on a shared machine
# wall time would charge whatever ran when the process was preempted.
PROFILED = """
import cProfile, runpy, sys, time
out, sys.argv = sys.argv[1], ["zenform", *sys.argv[2:]]
profile = cProfile.Profile(time.thread_time)
profile.enable()
try:
    runpy.run_module("zenform.experiments.cli", run_name="__main__")
except SystemExit:
    pass
finally:
    profile.disable()
    profile.dump_stats(out)
"""
SEED = 11


def overrides(n: int, duration: float, phase: str) -> list[str]:
    """The `--set`s that scale base-n30 to n robots at its density."""
    side = math.sqrt(n / DENSITY)
    return [
        f"swarm.n={n}",
        f"swarm.area=[{side:.3f}, {side:.3f}]",
        f"run.duration={duration}",
        "run.stop_when_formed=false",
        "run.start_timeout=300.0",
        f'clocks.phase="{phase}"',
    ]


# --------------------------------------------------------------------------- the stand-ins


async def role_swarm(endpoint: str, overrides_: list[str], workdir: Path, first: int = 0) -> None:
    """Play robots first..n-1 of the run: broadcast at each sample, take deliveries there.

    Prints ``started WALL0`` (the run's wall time of simulated 0) once the world starts.
    """
    config = load_config(BASE, overrides_)
    n, T = config.swarm.n, config.params.T
    clocks = clocks_of(config)
    clock = [clocks[i] if clocks else None for i in range(n)]
    positions = initial_conditions(config).positions.astype(float).tolist()
    angle = np.random.default_rng(SEED).uniform(0.0, 2.0 * math.pi, n)
    velocity = (DRIFT * np.stack([np.cos(angle), np.sin(angle)], axis=1)).tolist()
    keys = Keys(RUN)
    credentials = read_credentials(workdir / "credentials.json")
    started = asyncio.Event()
    control: dict[str, Any] = {}

    def on_control(_key: str, data: bytes) -> None:
        msg = codec.decode_control(data)
        control[msg.command] = msg
        if msg.command == "start":
            started.set()

    async with contextlib.AsyncExitStack() as stack:
        pubs: dict[int, Any] = {}
        inboxes: dict[int, Any] = {}
        for i in range(first, n):
            login = credentials.login(robot_user(i))
            bridge = await stack.enter_async_context(
                open_bridge(client(endpoint, security=Security(login=login)))
            )
            pubs[i] = bridge.publisher(keys.broadcast(i), drop=True)
            inboxes[i] = bridge.inbox(keys.deliveries(i), codec.MAX_DELIVERY_BYTES, 64)
            if i == first:
                bridge.subscribe(keys.control, on_control, codec.MAX_SMALL_BYTES)
            bridge.declare_token(keys.agent_alive(i))
        await asyncio.wait_for(started.wait(), 300.0)
        start = control["start"]
        wall0, speed = start.wall0, start.speed
        print(f"started {wall0!r}", flush=True)

        def sample_time(i: int, k: int) -> float:
            c = clock[i]
            return c.time(k) if c is not None else k * T

        due = [(sample_time(i, 0), i, 0) for i in range(first, n)]
        heapq.heapify(due)
        on_time = late_ticks = deliveries = sent = 0
        lateness: list[float] = []
        duration = config.run.duration
        while due and "stop" not in control:
            t, i, k = due[0]
            if t >= duration:
                break
            wait = wall0 + t / speed - time.time()
            if wait > 0:
                await asyncio.sleep(wait)
            now = (time.time() - wall0) * speed
            while due and due[0][0] <= now:  # every sample that is due: one pass
                t, i, k = heapq.heappop(due)
                heapq.heappush(due, (sample_time(i, k + 1), i, k + 1))
                got = False
                for _key, payload in inboxes[i].take():
                    batch = codec.decode_delivery(payload, i, n)
                    deliveries += len(batch.messages)
                    got = got or batch.k == k
                on_time += got
                late_ticks += not got
                (x, y), (vx, vy) = positions[i], velocity[i]
                msg = StateMsg(i, k, t, x + vx * t, y + vy * t, vx, vy, SHARED, late=now - t)
                pubs[i].put(STATE.encode(msg))
                sent += 1
                lateness.append(now - t)
        print("done", flush=True)
        print(
            json.dumps(
                {
                    "samples": on_time + late_ticks,
                    "ticks_on_time": on_time,
                    "deliveries": deliveries,
                    "sent": sent,
                    "send_lateness_p99": float(np.percentile(lateness, 99)) if lateness else None,
                }
            ),
            flush=True,
        )
        with contextlib.suppress(TimeoutError):  # let the world end the run
            await asyncio.wait_for(_until(lambda: "stop" in control), 30.0)


async def _until(done: Any) -> None:
    while not done():
        await asyncio.sleep(0.05)


# --------------------------------------------------------------------------- the driver


def cpu_seconds(pid: int, thread: int | None = None) -> float:
    """User + system CPU a live process (or one of its threads) has used, s (/proc)."""
    path = f"/proc/{pid}/stat" if thread is None else f"/proc/{pid}/task/{thread}/stat"
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def _line(p: subprocess.Popen[str], want: str, timeout: float) -> str:
    """Read lines of `p` until one starts with `want` (a RuntimeError at EOF)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = p.stdout.readline() if p.stdout else ""
        if not line:
            raise RuntimeError(f"expected {want!r}, the process ended (code {p.poll()})")
        if line.startswith(want):
            return line
    raise RuntimeError(f"expected {want!r} within {timeout:g} s")


def extract(ref: str, into: Path) -> Path:
    """The tree of commit `ref` of this repository, extracted into `into`."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def measure(
    tree: Path, n: int, duration: float, phase: str, workdir: Path, profile: Path | None
) -> dict[str, Any]:
    """One run of the world of `tree` against n stand-ins; its figures."""
    endpoint = loopback(free_port())
    sets = overrides(n, duration, phase)
    access = Access(workdir / "credentials.json")
    out = workdir / f"run-{tree.name}-{n}"
    world_cmd = [sys.executable, "-m", "zenform.experiments.cli"]
    if profile is not None:
        profile.mkdir(parents=True, exist_ok=True)
        world_cmd = [sys.executable, "-c", PROFILED, str(profile / f"world-{tree.name}-n{n}.prof")]
    world_cmd += ["world", str(BASE), "--listen", endpoint,
                  "--run", RUN, "--out", str(out), "--quiet", *access.argv()]  # fmt: skip
    for s in sets:
        world_cmd += ["--set", s]
    env = tree_env(tree)
    world = subprocess.Popen(
        world_cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, cwd=tree, env=env
    )
    swarm = None
    try:
        _line(world, "zenform-world ready", 120.0)
        swarm_cmd = [sys.executable, __file__, "--role", "swarm", "--endpoint", endpoint,
                     "--workdir", str(workdir)] + [f"--set={s}" for s in sets]  # fmt: skip
        swarm = subprocess.Popen(
            swarm_cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        _line(swarm, "started", 300.0)
        cpu0, py0, wall0 = cpu_seconds(world.pid), cpu_seconds(world.pid, world.pid), time.time()
        swarm0 = cpu_seconds(swarm.pid)
        _line(swarm, "done", duration + TIMEOUT)
        cpu1, py1, wall1 = cpu_seconds(world.pid), cpu_seconds(world.pid, world.pid), time.time()
        swarm1 = cpu_seconds(swarm.pid)
        figures = json.loads(_line(swarm, "{", 30.0))
        swarm.wait(60.0)
        world.wait(120.0)
    finally:
        for p in (swarm, world):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    T = load_config(BASE, sets).params.T
    robot_periods = n * (wall1 - wall0) / T
    return {
        "tree": tree.name,
        "n": n,
        "cpu_us": (cpu1 - cpu0) / robot_periods * 1e6,
        "python_us": (py1 - py0) / robot_periods * 1e6,
        "cores": (cpu1 - cpu0) / (wall1 - wall0),
        "on_time": figures["ticks_on_time"] / max(1, figures["samples"]),
        "per_period": figures["deliveries"] / max(1, figures["samples"]),
        "send_p99_ms": (figures["send_lateness_p99"] or float("nan")) * 1e3,
        "swarm_cores": (swarm1 - swarm0) / (wall1 - wall0),
    }


def print_medians(
    rows: dict[str, list[dict[str, Any]]], figures: tuple[tuple[str, str, str], ...]
) -> dict[str, float]:
    """Print each tree's figures as median [range] of its runs; its median CPU per step."""
    medians = {}
    for name, got in rows.items():
        cells = []
        for key, heading, f in figures:
            v = [g[key] for g in got]
            cells.append(f"{heading} {statistics.median(v):{f}} [{min(v):{f}}, {max(v):{f}}]")
        medians[name] = statistics.median(g["cpu_us"] for g in got)
        print(f"  {name}: " + "; ".join(cells), flush=True)
    return medians


FIGURES = (  # (key, heading, format)
    ("cpu_us", "world µs/robot-period", ".1f"),
    ("python_us", "its Python thread", ".1f"),
    ("cores", "world cores", ".2f"),
    ("on_time", "ticks on time", ".1%"),
    ("per_period", "deliveries/period", ".2f"),
    ("send_p99_ms", "stand-ins late p99 ms", ".1f"),
    ("swarm_cores", "stand-ins cores", ".2f"),
)


def main(args: argparse.Namespace) -> None:
    """Every size, every repeat, each tree in turn; then medians, ranges and ratios."""
    print(f"{os.cpu_count()} cores; load average at start "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="worldcost-") as tmp:
        work = Path(tmp)
        trees = [ROOT]
        if args.baseline:
            trees.insert(0, extract(args.baseline, work / f"baseline-{args.baseline[:10]}"))
        for n in args.sizes:
            write_credentials(work / "credentials.json", Credentials.fresh(n))
            rows: dict[str, list[dict[str, Any]]] = {t.name: [] for t in trees}
            for r in range(args.repeats):
                for tree in trees:
                    row = measure(tree, n, args.duration, args.phases, work, args.profile)
                    rows[tree.name].append(row)
                    load = os.getloadavg()[0]
                    print(f"N = {n} repeat {r + 1} {tree.name}: " + ", ".join(
                        f"{h} {row[k]:{f}}" for k, h, f in FIGURES) + f" (load {load:.2f})",
                        flush=True)  # fmt: skip
            print(f"N = {n}, {args.phases} phases, {args.duration:g} s, median [range] "
                  f"of {args.repeats}:")  # fmt: skip
            medians = print_medians(rows, FIGURES)
            if len(trees) == 2:
                a, b = (t.name for t in trees)
                print(f"  world CPU per robot-period, {b} / {a}: {medians[b] / medians[a]:.2f}")
    print(f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=("swarm",), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        help=argparse.SUPPRESS)  # fmt: skip
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    parser.add_argument("--phases", default="random", choices=("random", "aligned"))
    parser.add_argument("--baseline", metavar="REF", help="a commit to compare against")
    parser.add_argument("--profile", type=Path, metavar="DIR", help="cProfile every world")
    args = parser.parse_args()
    if args.role == "swarm":
        asyncio.run(role_swarm(args.endpoint, args.overrides, args.workdir))
    else:
        main(args)


if __name__ == "__main__":
    _cli()
