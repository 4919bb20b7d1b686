"""What a garbage flood costs the hub: CPU per put its rate limit drops, by thread.

Two processes on loopback: a hub (a router session with the world's `downsampling` on
robot keys, as in every async launch) and a flooder (a client putting 64 random bytes on
a robot key as fast as Zenoh takes them: express puts, each its own batch, as a robot's
are, blocking when the link is full so that every one reaches the hub; it reports how
many it sent). For `--seconds` the hub's threads' CPU is read from /proc, `--repeats`
times, each mode in turn: ``counter on`` (the refusal counter,
`transport.refusals.RefusalTap`, as the world of every authenticated launch runs it),
``counter off``, and Zenoh settings of the hub tried against the cost (``one rx
thread``: ``ZENOH_RUNTIME``; ``small rx buffer``: ``transport/link/rx/buffer_size``;
``small so_rcvbuf``: the listening endpoint's TCP receive buffer). It prints the hub's
CPU by thread (the Python thread that counts is ``python``, Zenoh's are ``rx-*``,
``acc-*``, ...), the puts a second the flooder sent, the hub's CPU per put, the drops a
second the counter saw, and the load average.

Run: `.venv/bin/python experiments/bench/hubdrop.py [--seconds S] [--repeats R]
[--modes MODE ...]`.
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
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from zenform.transport import session as session_module
from zenform.transport.bridge import open_bridge
from zenform.transport.keys import Keys
from zenform.transport.refusals import RefusalTap
from zenform.transport.security import rate_limits
from zenform.transport.session import Endpoints, Security, client, free_port, hub, loopback

RUN = "hubdrop-bench"
MAX_HZ = 30.0  # the rate limit: 3 x a robot's 10 samples a second, as at T = 0.1 s
PAYLOAD_BYTES = 64
BURST = 256  # puts between two turns of the flooder's loop
WARM_UP = 1.0  # s of flood before the hub's CPU is read
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
READY = "flooding"
FLOODER_ENV = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}


@dataclass(frozen=True)
class Mode:
    """One way of running the hub.

    Attributes:
        counted: whether the refusal counter runs (as in every authenticated launch).
        settings: Zenoh config of the hub beyond a launch's (path: value).
        env: environment of the hub's process beyond this one's.
        endpoint_suffix: appended to the hub's listen endpoint (per-link settings).
    """

    counted: bool
    settings: dict[str, Any] = field(default_factory=dict)
    env: dict[str, str] = field(default_factory=dict)
    endpoint_suffix: str = ""


MODES = {
    "counter on": Mode(counted=True),
    "counter off": Mode(counted=False),
    "one rx thread": Mode(counted=False, env={"ZENOH_RUNTIME": "(rx: (worker_threads: 1))"}),
    "small rx buffer": Mode(counted=False, settings={"transport/link/rx/buffer_size": 8192}),
    "small so_rcvbuf": Mode(counted=False, endpoint_suffix="#so_rcvbuf=16384"),
}
DEFAULT_MODES = ["counter on", "counter off"]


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
    cores: collections.defaultdict[str, float] = collections.defaultdict(float)
    for tid, (name, cpu) in after.items():
        cores[name] += (cpu - before.get(tid, (name, 0.0))[1]) / wall
    return dict(cores)


def with_settings(settings: dict[str, Any]) -> None:
    """Make every session of this process insert `settings` (Zenoh config path: value)."""
    plain = session_module.zenoh_config

    def configured(endpoints: Endpoints) -> Any:  # a zenoh.Config
        config = plain(endpoints)
        for path, value in settings.items():
            config.insert_json5(path, json.dumps(value))
        return config

    session_module.zenoh_config = configured


async def role_hub(endpoint: str, seconds: float, counted: bool) -> None:
    """Be the hub while a flooder floods; print its CPU by thread as one JSON line."""
    tap = RefusalTap() if counted else None
    if tap is not None:
        tap.start()  # sets RUST_LOG for this process: not for the flooder (FLOODER_ENV)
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
                stdout=subprocess.PIPE, text=True, env=FLOODER_ENV,
            )  # fmt: skip
            try:
                await asyncio.to_thread(flooder.stdout.readline)  # type: ignore[union-attr]
                sent = SentCounter(flooder.stdout)  # type: ignore[arg-type]
                await asyncio.sleep(WARM_UP)
                dropped0 = tap.counts()["rate_limited"] if tap else 0
                t0, before, sent0 = time.monotonic(), thread_cpu(), sent.last
                await asyncio.sleep(seconds)
                wall, after, sent1 = time.monotonic() - t0, thread_cpu(), sent.last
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
        "puts_per_s": put_rate(sent0, sent1),
        "passed": passed,
    }
    sys.stderr.write(json.dumps(figures) + "\n")  # stdout is the counter's pipe


async def role_flood(endpoint: str) -> None:
    """Put garbage on robot 0's broadcast key as fast as Zenoh takes it, until killed.

    Express puts (each its own batch, as a robot's are) that block when the link is
    full, so every one reaches the hub; after each burst a line ``TIME SENT`` (the
    system's monotonic clock, the puts so far) tells the hub how many it was sent.
    """
    rng = random.Random(1)
    garbage = [rng.randbytes(PAYLOAD_BYTES) for _ in range(BURST)]
    sent = 0
    async with open_bridge(client(endpoint)) as bridge:
        pub = bridge.publisher(Keys(RUN).broadcast(0), drop=False)
        print(READY, flush=True)
        while True:
            for payload in garbage:
                pub.put(payload)
            sent += BURST
            print(f"{time.monotonic()} {sent}", flush=True)
            await asyncio.sleep(0)


class SentCounter:
    """Follows the flooder's ``TIME SENT`` lines in a thread; the latest is `last`."""

    def __init__(self, stream: IO[str]) -> None:
        self.last = (time.monotonic(), 0)
        self._thread = threading.Thread(target=self._follow, args=(stream,), daemon=True)
        self._thread.start()

    def _follow(self, stream: IO[str]) -> None:
        for line in stream:
            fields = line.split()
            if len(fields) == 2:  # not a line Zenoh logged
                self.last = (float(fields[0]), int(fields[1]))


def put_rate(first: tuple[float, int], last: tuple[float, int]) -> float:
    """Puts a second between two of the flooder's readings."""
    return (last[1] - first[1]) / max(1e-9, last[0] - first[0])


def measure(seconds: float, mode: Mode) -> dict[str, Any]:
    """One hub under one flood; its figures."""
    args = ["--role", "hub", "--endpoint", loopback(free_port()) + mode.endpoint_suffix,
            "--seconds", str(seconds), "--settings", json.dumps(mode.settings)]  # fmt: skip
    result = subprocess.run(
        [sys.executable, __file__, *args, *(["--counted"] if mode.counted else [])],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=seconds + 60,
        env={**os.environ, **mode.env},
    )  # fmt: skip
    return json.loads(result.stderr.strip().splitlines()[-1])


def main(seconds: float, repeats: int, modes: list[str]) -> None:
    """Each mode in turn, `repeats` times; the medians and ranges."""
    print(f"{os.cpu_count()} cores; load average at start {os.getloadavg()}")
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in modes}
    for r in range(repeats):
        for mode, got in runs.items():
            got.append(measure(seconds, MODES[mode]))
            cores = got[-1]["cores"]
            threads = ", ".join(f"{k} {v:.3f}" for k, v in sorted(cores.items()) if v >= 0.005)
            hub_cores, puts = sum(cores.values()), got[-1]["puts_per_s"]
            print(
                f"repeat {r + 1} {mode}: hub {hub_cores:.3f} cores, {puts:.0f} puts/s "
                f"({hub_cores / max(puts, 1e-9) * 1e6:.1f} us each), "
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
        puts = [g["puts_per_s"] for g in got]
        each = [sum(g["cores"].values()) / max(g["puts_per_s"], 1e-9) * 1e6 for g in got]
        print(f"{mode} (cores, median [range] of {repeats}): " + "; ".join(cells)
              + f"; puts/s {statistics.median(puts):.0f} [{min(puts):.0f}, {max(puts):.0f}]"
              + f"; us of hub CPU a put {statistics.median(each):.1f} "
              f"[{min(each):.1f}, {max(each):.1f}]"
              + f"; drops/s counted {statistics.median(drops):.0f}")  # fmt: skip


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=("hub", "flood"))
    parser.add_argument("--endpoint")
    parser.add_argument("--counted", action="store_true")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--settings", default="{}", help=argparse.SUPPRESS)
    parser.add_argument("--modes", nargs="+", choices=list(MODES), default=DEFAULT_MODES)
    args = parser.parse_args()
    if args.role == "hub":
        with_settings(json.loads(args.settings))
        asyncio.run(role_hub(args.endpoint, args.seconds, args.counted))
    elif args.role == "flood":
        asyncio.run(role_flood(args.endpoint))
    else:
        main(args.seconds, args.repeats, args.modes)


if __name__ == "__main__":
    _cli()
