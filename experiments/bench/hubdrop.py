"""What a garbage flood costs the hub: CPU per put its rate limit drops, by thread.

Two processes on loopback: a hub (a router session with the world's `downsampling` on
robot keys, as in every async launch) and a flooder (a client putting 64 random bytes on
a robot key as fast as Zenoh takes them). For `--seconds` the hub's threads' CPU is read
from /proc, with the refusal counter (`transport.refusals.RefusalTap`, as the world of
every authenticated launch runs it) and without, in turn, `--repeats` times. It prints
the hub's CPU by thread (the Python thread that counts is ``python``, Zenoh's are
``rx-*``, ``acc-*``, ...), the drops a second the counter saw, and the load average.

Run: `.venv/bin/python experiments/bench/hubdrop.py [--seconds S] [--repeats R]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import random
import statistics
import subprocess
import sys
import time
from pathlib import Path

from transport.bridge import open_bridge
from transport.keys import Keys
from transport.refusals import RefusalTap
from transport.security import rate_limits
from transport.session import Security, client, free_port, hub, loopback

RUN = "hubdrop-bench"
MAX_HZ = 30.0  # the rate limit: 3 x a robot's 10 samples a second, as at T = 0.1 s
PAYLOAD_BYTES = 64
BURST = 256  # puts between two turns of the flooder's loop
WARM_UP = 1.0  # s of flood before the hub's CPU is read
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
READY = "flooding"


def thread_cpu() -> dict[int, tuple[str, float]]:
    """This process's threads: id -> (name, CPU seconds); the main thread is ``main``."""
    found = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            stat = (task / "stat").read_text()
            name = (task / "comm").read_text().strip()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        tid = int(task.name)
        found[tid] = (
            "main" if tid == os.getpid() else name,
            (int(fields[11]) + int(fields[12])) / CLOCK_TICKS,
        )
    return found


def by_name(
    before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]], wall: float
) -> dict[str, float]:
    """Cores used between two `thread_cpu` readings, summed by thread name."""
    cores: collections.Counter[str] = collections.Counter()
    for tid, (name, cpu) in after.items():
        cores[name] += (cpu - before.get(tid, (name, 0.0))[1]) / wall
    return dict(cores)


async def role_hub(endpoint: str, seconds: float, counted: bool) -> None:
    """Be the hub while a flooder floods; print its CPU by thread as one JSON line."""
    tap = RefusalTap() if counted else None
    if tap is not None:
        tap.start()
    keys = Keys(RUN)
    security = Security(downsampling=json.dumps(rate_limits(keys, MAX_HZ)))
    passed = 0

    def on_put(_key: str, _data: bytes) -> None:
        nonlocal passed
        passed += 1

    try:
        async with open_bridge(hub(endpoint, security=security)) as bridge:
            bridge.subscribe(keys.broadcast(0), on_put, PAYLOAD_BYTES)
            flooder = subprocess.Popen(
                [sys.executable, __file__, "--role", "flood", "--endpoint", endpoint],
                stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            try:
                await asyncio.to_thread(flooder.stdout.readline)  # type: ignore[union-attr]
                await asyncio.sleep(WARM_UP)
                dropped0 = tap.counts()["rate_limited"] if tap else 0
                t0, before = time.monotonic(), thread_cpu()
                await asyncio.sleep(seconds)
                wall, after = time.monotonic() - t0, thread_cpu()
                dropped = (tap.counts()["rate_limited"] - dropped0) if tap else 0
            finally:
                flooder.kill()
                flooder.wait(10)
    finally:
        if tap is not None:
            tap.stop()
    figures = {
        "cores": by_name(before, after, wall),
        "drops_per_s": dropped / wall,
        "passed": passed,
    }
    sys.stderr.write(json.dumps(figures) + "\n")  # stdout is the counter's pipe


async def role_flood(endpoint: str) -> None:
    """Put garbage on robot 0's broadcast key as fast as Zenoh takes it, until killed."""
    rng = random.Random(1)
    garbage = [rng.randbytes(PAYLOAD_BYTES) for _ in range(BURST)]
    async with open_bridge(client(endpoint)) as bridge:
        pub = bridge.publisher(Keys(RUN).broadcast(0), drop=True)
        print(READY, flush=True)
        while True:
            for payload in garbage:
                pub.put(payload)
            await asyncio.sleep(0)


def measure(seconds: float, counted: bool) -> dict:
    """One hub under one flood; its figures."""
    args = ["--role", "hub", "--endpoint", loopback(free_port()), "--seconds", str(seconds)]
    result = subprocess.run(
        [sys.executable, __file__, *args, *(["--counted"] if counted else [])],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=seconds + 60,
    )  # fmt: skip
    return json.loads(result.stderr.strip().splitlines()[-1])


def main(seconds: float, repeats: int) -> None:
    """Counter on and off, in turn; the medians and ranges."""
    print(f"{os.cpu_count()} cores; load average at start {os.getloadavg()}")
    runs: dict[str, list[dict]] = {"counter on": [], "counter off": []}
    for r in range(repeats):
        for mode, got in runs.items():
            got.append(measure(seconds, mode == "counter on"))
            cores = got[-1]["cores"]
            threads = ", ".join(f"{k} {v:.3f}" for k, v in sorted(cores.items()) if v >= 0.005)
            print(
                f"repeat {r + 1} {mode}: hub {sum(cores.values()):.3f} cores, "
                f"{got[-1]['drops_per_s']:.0f} drops/s counted; {threads}",
                flush=True,
            )
    print(f"load average at the end {os.getloadavg()}")
    for mode, got in runs.items():
        names = sorted({k for g in got for k in g["cores"]})
        cells = []
        for name in ["all", *names]:
            v = [
                sum(g["cores"].values()) if name == "all" else g["cores"].get(name, 0.0)
                for g in got
            ]
            if max(v) >= 0.005:
                cells.append(f"{name} {statistics.median(v):.3f} [{min(v):.3f}, {max(v):.3f}]")
        drops = [g["drops_per_s"] for g in got]
        print(f"{mode} (cores, median [range] of {repeats}): " + "; ".join(cells)
              + f"; drops/s counted {statistics.median(drops):.0f}")  # fmt: skip


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=("hub", "flood"))
    parser.add_argument("--endpoint")
    parser.add_argument("--counted", action="store_true")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.role == "hub":
        asyncio.run(role_hub(args.endpoint, args.seconds, args.counted))
    elif args.role == "flood":
        asyncio.run(role_flood(args.endpoint))
    else:
        main(args.seconds, args.repeats)


if __name__ == "__main__":
    _cli()
