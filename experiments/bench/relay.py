"""Relay throughput: deliveries/s through the world broker against raw Zenoh pub -> sub.

What it measures, in one run, on loopback, each party a process of its own:

* raw: two processes. A sender (a Zenoh client) publishes N broadcast-sized payloads as
  fast as Zenoh takes them to a receiver that is itself the hub (a router session, as
  the world is) and counts them through the same asyncio bridge the agents use.
  Messages/s at the receiver.
* hop: three processes. The same sender and receiver, both clients, of a hub that
  does the least a relay in Python can: decode each broadcast (`STATE.decode`)
  and put it on to the receiver at once (DROP, as the world forwards). Messages/s at
  the receiver: what one Python process in the middle costs, without the world.
* broker: three processes. The same sender and receiver, both clients, as robots 0
  and 1 of an async run (1 m apart, r = 3 m) of the real world broker (`zenform
  world`, log on). The sender publishes N valid broadcasts on its key; the broker
  decodes each, checks the range, logs its delivery decision and forwards it in the
  receiver's delivery batch. Deliveries/s at the receiver.

With `--security usrpwd` the broker run is authenticated as every launch is (the
world's usrpwd dictionary and per-robot access control, the two robots logging in
with their own credentials); with `--security tls` also over mutual TLS (certificates
from `zenform certs`); `--compare` measures none, usrpwd and tls side by side, in
turn, and prints each one's median and range. The world's per-robot rate limit is off
here (`--no-rate-limit`): it would cap the relay at 3 messages a robot's period.

Rates are counted between the receiver's first and last message. The senders use BLOCK
congestion control; the broker forwards with DROP, as it does in every async run, so
under overload some deliveries are dropped: the script prints how many, and the rate
counts only what arrived. The receiver stops once the sender has finished and nothing
came for 2 s (before, a 2 s pause alone stopped it: on a busy machine a starved sender
pauses that long, and raw runs with BLOCK showed up to half their messages "dropped").
The ratios broker/raw (against the target >= 0.5) and broker/hop are printed, and the
CPU time the process in the middle (the hop, the world) used per message: the figure
that moves least when the machine is shared.

Why the ratio is not the 0.71 noted when this bench was written: that figure does not
come back. The bench as it was then (commit 4caa32e, run from `git archive` with
today's venv) gave broker/raw 0.34 on this machine on 15 Dec 2026 (raw 41k msg/s,
broker 6.4k-13.9k deliveries/s, load average 35-52), and repeats of either path
differ by 2x and more when the machine is shared: one reading of 0.71 says little.
What limits the broker path is the world's own Python work per broadcast (decode, the
range check, the channel's decision, the decision and timing records, the batch to
the receiver), ~50-100 µs, against Zenoh's ~20 µs a message; the hop figure shows how
much of that gap a bare Python hop already makes.

Run: `.venv/bin/python experiments/bench/relay.py [--messages N] [--repeats R]
[--security none|usrpwd|tls | --compare]`.
A benchmark, not a test: it prints its figures and exits 0 either way.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from zenform.agents.wire import STATE
from zenform.experiments.run.certs import make_certificates
from zenform.experiments.run.fleet import Access
from zenform.transport import codec
from zenform.transport.bridge import open_bridge
from zenform.transport.codec import StateMsg
from zenform.transport.keys import Keys
from zenform.transport.security import Credentials, robot_user, write_credentials
from zenform.transport.session import Security, client, free_port, hub, loopback

ROOT = Path(__file__).resolve().parents[2]
RAW_KEY = "bench/raw"
HOP_KEY = "bench/hop"  # where the hop puts what it relays
RUN = "relay-bench"
SHARED = (2, 0.3, 1.2, 1, 0, 1, False, False, False, 0, (1.5, 0.0, 2), None)
TIMEOUT = 120.0  # s for any one party
IDLE = 2.0  # s without a message, once the sender is done, after which the receiver stops
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def broadcast(seq: int) -> bytes:
    """A valid broadcast of robot 0 (about the size of a real one)."""
    return STATE.encode(StateMsg(0, seq, seq * 1e-4, 0.0, 0.0, 0.1, 0.0, SHARED))


# --------------------------------------------------------------------------- roles


def access_of(workdir: str | None, security: str) -> Access:
    """The bench's credentials and certificates in `workdir` (made by `measure`)."""
    if security == "none" or workdir is None:
        return Access()
    tls = Path(workdir) / "certs" if security == "tls" else None
    return Access(Path(workdir) / "credentials.json", tls)


def scheme(endpoint: str, security: str) -> str:
    """The endpoint with tls/ for the tls mode."""
    return endpoint.replace("tcp/", "tls/", 1) if security == "tls" else endpoint


async def role_receive(endpoint: str, mode: str, expected: int, security: Security) -> None:
    """Count what arrives (raw messages, or the deliveries in the broker's batches)."""
    keys = Keys(RUN)
    times: list[float] = []
    last = [0.0]  # time of the latest message
    count = 0
    done = asyncio.Event()
    # The driver says on stdin when the sender has finished: only then does a pause mean
    # the rest was dropped (a sender starved on a busy machine also pauses).
    sent = asyncio.ensure_future(asyncio.to_thread(sys.stdin.readline))

    def on_raw(_key: str, _data: bytes) -> None:
        nonlocal count
        count += 1
        if count == 1:
            times.append(time.perf_counter())
        last[0] = time.perf_counter()
        if count >= expected:
            done.set()

    def on_delivery(key: str, data: bytes) -> None:
        nonlocal count
        batch = codec.decode_delivery(data, 1, 2)
        for sender, payload in batch.messages:
            STATE.decode(payload, sender, 2)  # the receiving agent decodes each
        if count == 0:
            times.append(time.perf_counter())
        count += len(batch.messages)
        last[0] = time.perf_counter()
        if count >= expected:
            done.set()

    endpoints = hub(endpoint) if mode == "raw" else client(endpoint, security=security)
    async with open_bridge(endpoints) as bridge:
        if mode == "raw":
            bridge.subscribe(RAW_KEY, on_raw, codec.MAX_STATE_BYTES)
        elif mode == "hop":
            bridge.subscribe(HOP_KEY, on_raw, codec.MAX_STATE_BYTES)
        else:
            bridge.subscribe(keys.deliveries(1), on_delivery, codec.MAX_DELIVERY_BYTES)
            bridge.subscribe(keys.pose(1), lambda _k, _d: None, codec.MAX_SMALL_BYTES)
            bridge.declare_token(keys.agent_alive(1))
        print("ready", flush=True)
        deadline = time.monotonic() + TIMEOUT
        seen = -1
        while not done.is_set() and time.monotonic() < deadline:
            if sent.done() and count == seen:  # sender done, nothing for IDLE s: dropped
                break
            seen = count
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), IDLE)
    elapsed = last[0] - times[0] if times else float("nan")
    print(json.dumps({"count": count, "seconds": elapsed}), flush=True)
    await sent


async def role_send(endpoint: str, mode: str, messages: int, security: Security) -> None:
    """Publish `messages` broadcasts of robot 0 as fast as Zenoh takes them."""
    keys = Keys(RUN)
    payloads = [broadcast(seq) for seq in range(messages)]
    async with open_bridge(client(endpoint, security=security)) as bridge:
        if mode in ("raw", "hop"):
            pub = bridge.publisher(RAW_KEY, drop=False)
        else:
            started = asyncio.Event()
            bridge.subscribe(keys.control, lambda _k, _d: started.set(), codec.MAX_SMALL_BYTES)
            bridge.subscribe(keys.pose(0), lambda _k, _d: None, codec.MAX_SMALL_BYTES)
            bridge.declare_token(keys.agent_alive(0))
            await asyncio.wait_for(started.wait(), TIMEOUT)
            pub = bridge.publisher(keys.broadcast(0), drop=False)
        for i, payload in enumerate(payloads):
            pub.put(payload)
            if i % 256 == 0:
                await asyncio.sleep(0)  # let the bridge run, as an agent's loop would
        print("sent", flush=True)


async def role_hop(endpoint: str) -> None:
    """The bare relay: a hub that decodes each broadcast and puts it on, until stdin ends."""
    async with open_bridge(hub(endpoint)) as bridge:
        out = bridge.publisher(HOP_KEY, drop=True)

        def relay(_key: str, data: bytes) -> None:
            STATE.decode(data, 0, 2)
            out.put(data)

        bridge.subscribe(RAW_KEY, relay, codec.MAX_STATE_BYTES)
        print("ready", flush=True)
        await asyncio.to_thread(sys.stdin.read)  # the driver closes it when it is done


# --------------------------------------------------------------------------- driver


def _spawn(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, __file__, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def _await_line(p: subprocess.Popen[str], want: str) -> None:
    line = p.stdout.readline() if p.stdout else ""
    if not line.startswith(want):
        raise RuntimeError(f"expected {want!r} from a bench process, got {line!r}")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time a live process has used so far (/proc), s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def measure(mode: str, messages: int, workdir: Path, security: str = "none") -> tuple[float, float]:
    """Messages (raw, hop) or deliveries (broker) a second, and CPU a message in the middle.

    The second figure is the CPU the process in the middle (hop, world) used per
    message that arrived, µs (nan for raw, which has none).
    """
    endpoint = loopback(free_port())
    server = None
    protect: list[str] = []
    if mode == "hop":
        server = _spawn("--role", "hop", "--endpoint", endpoint)
        _await_line(server, "ready")
    if mode == "broker":
        endpoint = scheme(endpoint, security)
        if security != "none" and not (workdir / "credentials.json").exists():
            write_credentials(workdir / "credentials.json", Credentials.fresh(2))
            make_certificates(workdir / "certs", 2, ["127.0.0.1"])
        access = access_of(str(workdir), security)
        protect = ["--workdir", str(workdir), "--security", security]
        config = workdir / "relay.toml"
        config.write_text(
            'name = "relay"\nseed = 1\n[swarm]\nn = 2\nK0 = [2, 2]\n'
            "positions = [[0.0, 0.0], [1.0, 0.0]]\n[params]\nr = 3.0\n"
            '[run]\nmode = "async"\nduration = 3600.0\nstop_when_formed = false\n'
            "metric_period = 1.0\n"
        )
        server = subprocess.Popen(
            [sys.executable, "-m", "zenform.experiments.cli", "world", str(config), "--listen",
             endpoint, "--run", RUN, "--out", str(workdir / "run"), "--quiet",
             "--no-rate-limit", *access.argv()],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, cwd=ROOT,
        )  # fmt: skip
        _await_line(server, "zenform-world ready")
    receiver = _spawn("--role", "receive", "--endpoint", endpoint, "--mode", mode,
                      "--messages", str(messages), *protect)  # fmt: skip
    _await_line(receiver, "ready")
    cpu0 = cpu_seconds(server.pid) if server is not None else 0.0
    sender = _spawn("--role", "send", "--endpoint", endpoint, "--mode", mode,
                    "--messages", str(messages), *protect)  # fmt: skip
    try:
        sender.communicate(timeout=TIMEOUT)
        out, _ = receiver.communicate("sent\n", timeout=TIMEOUT + 10)
        cpu = cpu_seconds(server.pid) - cpu0 if server is not None else float("nan")
    finally:
        for p in (sender, receiver):
            if p.poll() is None:
                p.kill()
        if server is not None and mode == "hop":
            server.communicate(timeout=10)  # closes its stdin: it closes its session
        elif server is not None:
            server.terminate()
            server.communicate(timeout=10)
    result = json.loads(out.strip().splitlines()[-1])
    if result["count"] < messages:
        lost = 1 - result["count"] / messages
        print(f"  {mode}: {result['count']} of {messages} arrived ({lost:.1%} dropped under load)")
    return result["count"] / result["seconds"], cpu / max(1, result["count"]) * 1e6


def main(messages: int, repeats: int, security: str = "none") -> None:
    """Measure the three paths `repeats` times, in turn, and print medians and ratios."""
    rates: dict[str, list[float]] = {"raw": [], "hop": [], "broker": []}
    cpus: dict[str, list[float]] = {"hop": [], "broker": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for mode, got in rates.items():
                rate, cpu = measure(mode, messages, Path(tmp), security)
                got.append(rate)
                if mode in cpus:
                    cpus[mode].append(cpu)
            line = "   ".join(f"{k} {v[-1]:8.0f}" for k, v in rates.items())
            print(f"repeat {r + 1} (messages or deliveries/s): {line}", flush=True)
    m = {mode: statistics.median(got) for mode, got in rates.items()}
    for mode, what in (("raw", "raw Zenoh pub -> sub"), ("hop", "through a bare Python hop"),
                       ("broker", "through the world broker")):  # fmt: skip
        got = rates[mode]
        print(f"{what:26s}: {m[mode]:8.0f} /s (median of {repeats}, range "
              f"{min(got):.0f}-{max(got):.0f})")  # fmt: skip
    for mode, what in (("hop", "the hop"), ("broker", "the world")):
        got = cpus[mode]
        print(f"CPU of {what:9s} a message: {statistics.median(got):6.1f} µs (median, range "
              f"{min(got):.1f}-{max(got):.1f})")  # fmt: skip
    ratio = m["broker"] / m["raw"]
    verdict = "met" if ratio >= 0.5 else "NOT met"
    print(f"ratio broker / raw        : {ratio:.2f}  (target >= 0.5: {verdict})")
    print(f"ratio broker / hop        : {m['broker'] / m['hop']:.2f}")
    print(f"load average              : {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def compare(messages: int, repeats: int) -> None:
    """The broker path with no security, usrpwd + access control, and TLS, in turn."""
    rates: dict[str, list[float]] = {"none": [], "usrpwd": [], "tls": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for security, got in rates.items():
                got.append(measure("broker", messages, Path(tmp), security)[0])
            line = "   ".join(f"{k} {v[-1]:8.0f}" for k, v in rates.items())
            print(f"repeat {r + 1} (deliveries/s): {line}", flush=True)
    base = statistics.median(rates["none"])
    for security, got in rates.items():
        m = statistics.median(got)
        print(f"broker, {security:6s}: median {m:8.0f} deliveries/s, range {min(got):.0f}-"
              f"{max(got):.0f} ({repeats} runs), {m / base:.2f} x none")  # fmt: skip


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--role", choices=("receive", "send", "hop"))
    parser.add_argument("--endpoint")
    parser.add_argument("--mode", choices=("raw", "hop", "broker"))
    parser.add_argument("--messages", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--security", choices=("none", "usrpwd", "tls"), default="none")
    parser.add_argument("--compare", action="store_true", help="none, usrpwd, tls in turn")
    parser.add_argument("--workdir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    access = access_of(args.workdir, args.security)
    if args.role == "receive":
        security = access.client(robot_user(1)) if args.mode == "broker" else Security()
        asyncio.run(role_receive(args.endpoint, args.mode, args.messages, security))
    elif args.role == "hop":
        asyncio.run(role_hop(args.endpoint))
    elif args.role == "send":
        security = access.client(robot_user(0)) if args.mode == "broker" else Security()
        asyncio.run(role_send(args.endpoint, args.mode, args.messages, security))
    elif args.compare:
        compare(args.messages, args.repeats)
    else:
        main(args.messages, args.repeats, args.security)


if __name__ == "__main__":
    _cli()
