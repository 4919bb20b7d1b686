"""What a Zenoh client session costs a process: RSS, threads, time to open, idle CPU.

A process that hosts k robots (`run.agents_per_process`) opens k sessions, one per
robot, so that each logs in as its robot and the hub's access control and rate limit
stay per robot. This measures what that costs against one session: for each k it
starts a fresh process that opens k client sessions of one hub (another process, on a
free loopback port) and prints that process's VmRSS and thread count before and after,
the wall time to open them, and its CPU share while they sit idle for `IDLE_S`.

Run: `.venv/bin/python experiments/bench/sessions.py [--counts 1 10 25 50]`.
A benchmark, not a test: it prints a table and exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path

from zenform.transport.bridge import open_bridge
from zenform.transport.session import client, free_port, hub, loopback

IDLE_S = 3.0  # wall s the sessions sit open while CPU is counted
HUB_LIFETIME_S = 120.0  # the hub process ends by itself at the latest after this


def _status() -> tuple[int, int]:
    """This process's VmRSS (kB) and thread count."""
    rss = threads = 0
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1])
        elif line.startswith("Threads:"):
            threads = int(line.split()[1])
    return rss, threads


async def _serve(endpoint: str) -> None:
    async with open_bridge(hub(endpoint)):
        print("ready", flush=True)
        await asyncio.sleep(HUB_LIFETIME_S)


async def _open(endpoint: str, count: int) -> None:
    rss0, threads0 = _status()
    async with contextlib.AsyncExitStack() as stack:
        started = time.perf_counter()
        for _ in range(count):
            await stack.enter_async_context(open_bridge(client(endpoint)))
        opened = time.perf_counter() - started
        rss1, threads1 = _status()
        cpu0 = os.times()
        await asyncio.sleep(IDLE_S)
        cpu1 = os.times()
    idle = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / IDLE_S
    print(f"{count} {rss0} {rss1} {threads0} {threads1} {opened:.4f} {idle:.4f}", flush=True)


def main(counts: list[int]) -> None:
    """Measure each count in a fresh process against one hub and print the table."""
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    endpoint = loopback(free_port())
    me = [sys.executable, __file__]
    server = subprocess.Popen([*me, "--hub", endpoint], stdout=subprocess.PIPE, text=True)
    try:
        if server.stdout is None or server.stdout.readline().strip() != "ready":
            raise SystemExit("the hub did not come up")
        print(f"{'sessions':>8} {'RSS (MB)':>9} {'of which Zenoh':>15} {'per extra':>10} "
              f"{'threads':>8} {'open (ms)':>10} {'idle CPU':>9}")  # fmt: skip
        first: tuple[int, float] | None = None  # (count, MB) of the first row
        for count in counts:
            line = subprocess.run(
                [*me, "--open", endpoint, str(count)], capture_output=True, text=True, check=True
            ).stdout.split()
            _, rss0, rss1, _, threads, opened, idle = line
            mb, zenoh = int(rss1) / 1024, (int(rss1) - int(rss0)) / 1024
            # what each session beyond the first row's costs (Zenoh's runtime is paid once)
            extra = (mb - first[1]) / (count - first[0]) if first and count > first[0] else None
            first = first or (count, mb)
            shown = f"{extra:>10.2f}" if extra is not None else f"{'':>10}"
            print(f"{count:>8} {mb:>9.1f} {zenoh:>15.1f} {shown} {threads:>8} "
                  f"{float(opened) * 1e3:>10.0f} {float(idle):>9.1%}")  # fmt: skip
    finally:
        server.kill()
        server.wait()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[1, 10, 25, 50])
    parser.add_argument("--hub", help=argparse.SUPPRESS)
    parser.add_argument("--open", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.hub:
        asyncio.run(_serve(args.hub))
    elif args.open:
        asyncio.run(_open(args.open[0], int(args.open[1])))
    else:
        main(args.counts)
