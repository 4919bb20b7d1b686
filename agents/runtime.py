"""One robot as one asyncio process: its clock, its neighbour table, the law, Zenoh.

The robot asks the world for its parameters and initial state (``setup/<id>``),
announces itself with a liveliness token and then runs:

- lockstep: on its first pose it broadcasts its variables and position; then on each
  deliveries(k), which carry its own position, it runs one step of the law and answers
  with its command and its broadcast for step k + 1 (its new variables and the position
  (1) gives it at (k + 1)T);
- async: its own loop at period T from the world's start time. The world sends it one
  message a period, shortly before its sample: its pose, the velocity the world applies
  and the broadcasts that reached it, held in Zenoh until the robot takes it at its
  sample (so the process wakes once a period). Each step reads that pose (carried
  forward to the sample with that velocity), takes the neighbour table
  (agents.neighbours: each neighbour's message meant for this sample, its position
  carried forward to now), runs the law, and publishes its broadcast: the
  position it sampled, the velocity it commands (the world applies it from there), its
  new variables.

Failsafe: no pose for `FAILSAFE_PERIODS` periods, or the world's token gone, and the
robot commands zero velocity and says so in its own log (``agent-<id>.msgpack``).

One process may host several robots (`run_robots`): each is still its own `Agent` with
its own Zenoh session (so its own login, access control and rate limit at the hub),
token, clock, sequence numbers and log; they share only the event loop. A signal stops
them all, and one that fails takes the others down with it: the process is the unit
that lives and dies.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import os
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from zenform.agents.clock import SampleClock
from zenform.agents.controller import Controller
from zenform.agents.lawapi import LawError
from zenform.agents.lawload import find_law, params_of
from zenform.agents.lawrobot import LawRobot, law_memory
from zenform.agents.lawwire import LawWire, Wire
from zenform.agents.motion import predict
from zenform.agents.setup import RectangleStart, Setup, read_setup
from zenform.agents.slice import request_short_slice
from zenform.agents.state import AgentState
from zenform.agents.wire import RECTANGLE_WIRE
from zenform.transport import codec
from zenform.transport.bridge import Bridge, Inbox, open_bridge
from zenform.transport.codec import CommandMsg, PoseMsg, RejectCounter, Rejected, StateMsg
from zenform.transport.errors import TransportError
from zenform.transport.keys import Keys
from zenform.transport.session import INSECURE, Security, client

FAILSAFE_PERIODS = 3  # periods without a pose before the robot stops
INBOX_PERIODS = 64  # deliveries (one a period) held for a robot between its samples
WORLD_GRACE = 2.0  # wall s the robot waits, stopped, after the world vanished
PARENT_CHECK = 0.5  # wall s between checks that the launcher is still there
MAX_LATENCY_SAMPLES = 50_000
LOG_PREFIX = "agent-"

EXIT_OK = 0
EXIT_WORLD_LOST = 3
EXIT_ORPHANED = 4


class AgentError(Exception):
    """An agent could not start: no world, or a setup it cannot use."""


@dataclass(frozen=True)
class AgentOptions:
    """How to run one robot.

    Attributes:
        robot: its id, 0..n-1.
        run: the run's name (its key prefix).
        connect: the world's endpoints.
        log_dir: where to write its own log, or None.
        parent_pid: exit if this process (the launcher) goes away.
        setup_timeout: wall seconds to wait for the world.
        security: its login and TLS identity (none: an insecure run).
    """

    robot: int
    run: str
    connect: tuple[str, ...]
    log_dir: Path | None = None
    parent_pid: int | None = None
    setup_timeout: float = 60.0
    security: Security = INSECURE


def _robot_of(options: AgentOptions, setup: Setup) -> tuple[Controller | LawRobot, Wire]:
    """The robot a setup asks for, and the wire of its law."""
    start = setup.law
    if isinstance(start, RectangleStart):
        initial = AgentState.initial(options.robot, start.K, start.heading, start.phi)
        compiled = setup.engine == "fast"
        return Controller(initial, start.law, setup.variant, compiled=compiled), RECTANGLE_WIRE
    try:
        law = find_law(start.spec)
        params = params_of(law, start.values, start.n, start.T, start.vmax, start.r)
    except (LawError, TypeError) as exc:
        raise AgentError(f"robot {options.robot}: law {start.spec}: {exc}") from None
    v = setup.variant
    memory = law_memory(v.name == "robust", v.ttl, v.extrapolate, v.dedup)
    state = law.initial(start.start(options.robot), params)
    return LawRobot(law, params, state, start.T, memory), LawWire(law)


def last_sample_before(clock: SampleClock, t: float) -> float:
    """The time of the clock's latest sample before t (-inf if none), s."""
    k = clock.first_after(t)
    while k > 0 and clock.time(k - 1) >= t:
        k -= 1
    return clock.time(k - 1) if k > 0 else -math.inf


class AgentLog:
    """The robot's own append-only msgpack log (flushed per record: it is small)."""

    def __init__(self, path: Path | None) -> None:
        self._file: BinaryIO | None = open(path, "ab") if path is not None else None

    def write(self, record: dict[str, Any]) -> None:
        """Append and flush one record."""
        if self._file is not None:
            self._file.write(msgpack.packb(record, use_bin_type=True))
            self._file.flush()

    def close(self) -> None:
        """Close the file."""
        if self._file is not None:
            self._file.close()
            self._file = None


class Agent:
    """One robot, bridged to the world; driven by the bridge's handlers.

    Args:
        options: how it runs.
        setup: what the world told it.
        bridge: its Zenoh session.
        log: its own log.
    """

    def __init__(self, options: AgentOptions, setup: Setup, bridge: Bridge, log: AgentLog) -> None:
        self.id = options.robot
        self.options = options
        self.setup = setup
        self.T, self.vmax, self.n = setup.T, setup.vmax, setup.n
        self.bridge = bridge
        self.log = log
        self.keys = Keys(options.run)
        self.controller, self.law_wire = _robot_of(options, setup)
        clock = setup.clock
        self.clock = SampleClock(self.id, setup.T, setup.phase, clock.rate, clock.jitter, clock.key)
        self.rejected = RejectCounter()
        self.pose: PoseMsg | None = None
        self.pose_wall = 0.0  # wall time the pose arrived
        self.command = (0.0, 0.0)
        self.failsafe: str | None = None
        self.stepped = -1  # last lockstep step answered
        self.latencies: list[float] = []
        self.arrivals = 0  # deliveries received (async)
        self.late_arrivals = 0  # of which after the sample they were meant for
        self.wall0 = setup.wall0
        self.speed = setup.speed
        self.started = asyncio.Event()
        if setup.wall0 > 0.0:  # restarted into a run that goes on: join it now
            self.started.set()
        self.stopped = asyncio.Event()
        self.exit_code = EXIT_OK
        drop = setup.mode == "async"
        self._inbox: Inbox | None = None  # its deliveries, async (`wire`)
        self._broadcast = bridge.publisher(self.keys.broadcast(self.id), drop=drop)
        self._command = bridge.publisher(self.keys.command(self.id), drop=drop)

    def wire(self) -> None:
        """Subscribe to its own keys only."""
        b, k = self.bridge, self.keys
        b.subscribe(k.pose(self.id), self._on_pose, codec.MAX_SMALL_BYTES)
        if self.setup.mode == "async":
            # Taken at each sample (`run_async`), not as they come: one wake-up a period,
            # and Zenoh's receiving thread never waits for the interpreter.
            self._inbox = b.inbox(k.deliveries(self.id), codec.MAX_DELIVERY_BYTES, INBOX_PERIODS)
        else:
            b.subscribe(k.deliveries(self.id), self._on_deliveries, codec.MAX_DELIVERY_BYTES)
        b.subscribe(k.control, self._on_control, codec.MAX_SMALL_BYTES)
        b.watch_liveliness(k.world_alive, self._on_world)

    def all_rejected(self) -> dict[str, int]:
        """What this robot has rejected, by reason (the bridge's drops included)."""
        if not self.rejected.counts and not self.bridge.rejected.counts:
            return {}  # the usual case, every period: no counters to merge
        total = RejectCounter()
        for counts in (self.rejected.counts, self.bridge.rejected.counts):
            for reason, count in counts.items():
                total.add(reason, count)
        return total.as_dict()

    # ------------------------------------------------------------------ handlers

    def _on_pose(self, _key: str, data: bytes) -> None:
        msg = codec.decode_counted(codec.decode_pose, self.rejected, data, self.id, self.n)
        if msg is None:
            return
        self.pose, self.pose_wall = msg, time.time()
        if self.setup.mode == "lockstep":
            if msg.k != 0 or self.stepped >= 0:  # the world sends poses at step 0 only
                self.rejected.add("stale")
                return
            self._publish_state(0, msg.t, msg.x, msg.y, 0.0, self.controller.shared)

    def _on_deliveries(self, _key: str, data: bytes, used_at: float | None = None) -> None:
        """Take in one batch: the pose it carries, then each neighbour's broadcast.

        `used_at` is the sample it is taken at (async), s: what came after the sample
        that needed it is counted late. Without it, it is taken as it arrives.
        """
        batch = codec.decode_counted(codec.decode_delivery, self.rejected, data, self.id, self.n)
        if batch is None:
            return
        received = self._sim_now()
        last_sample = last_sample_before(self.clock, received if used_at is None else used_at)
        if batch.pose is not None and self.setup.mode == "async":
            x, y = batch.pose
            vx, vy = batch.velocity
            self.pose = PoseMsg(self.id, batch.k, batch.t, x, y, vx, vy)
            self.pose_wall = time.time()
        timed = self.setup.mode == "async"
        hear, rejected, n, me = self.controller.hear, self.rejected, self.n, self.id
        decode, heard = self.law_wire.codec.decode, self.law_wire.heard
        sent: list[float] = []
        for sender, payload in batch.messages:
            msg = codec.decode_counted(decode, rejected, payload, sender, n)
            if msg is None:
                continue
            if msg.id == me:
                rejected.add("id_mismatch")
                continue
            hear(heard(msg))
            if timed:
                sent.append(msg.t)
        if sent:
            self._count_arrivals(sent, received, last_sample)
        if self.setup.mode == "lockstep":
            self._lockstep_step(batch.k, batch.pose)

    def _count_arrivals(self, sent: list[float], received: float, last_sample: float) -> None:
        """Latency of deliveries sent at `sent` (s), and whether each came too late.

        One was needed at the first sample at least T/2 after it was sent
        (agents.neighbours): it came after that sample exactly when the robot's latest
        sample before `received` is at least T/2 after it was sent.
        """
        room = MAX_LATENCY_SAMPLES - len(self.latencies)
        if room > 0:
            speed = self.speed
            self.latencies.extend([(received - t) / speed for t in sent[:room]])
        half = self.T / 2
        self.arrivals += len(sent)
        self.late_arrivals += sum(1 for t in sent if last_sample >= t + half)

    def _on_control(self, _key: str, data: bytes) -> None:
        msg = codec.decode_counted(codec.decode_control, self.rejected, data)
        if msg is None:
            return
        if msg.command == "start" and not self.started.is_set():
            self.wall0, self.speed = msg.wall0, msg.speed
            self.started.set()
        elif msg.command == "stop":
            self.log.write({"kind": "stop", "reason": msg.reason})
            self.stopped.set()

    def _on_world(self, _key: str, alive: bool) -> None:
        if alive or self.stopped.is_set():
            return
        self._enter_failsafe("world lost")
        asyncio.get_running_loop().call_later(WORLD_GRACE, self._give_up, EXIT_WORLD_LOST)

    def stop(self, reason: str) -> None:
        """End the robot's run (a signal): stop moving, then leave."""
        self.log.write({"kind": "stop", "reason": reason})
        self._halt()
        self.stopped.set()

    def _give_up(self, code: int) -> None:
        self.exit_code = code
        self.stopped.set()

    # ------------------------------------------------------------------ stepping

    def _lockstep_step(self, k: int, pose: tuple[float, float] | None) -> None:
        """Step k: the law on what arrived, then command(k) and the broadcast of k + 1."""
        c = self.controller
        if pose is None or k <= self.stepped:
            self.rejected.add("stale")
            c.table.take()
            return
        self.stepped = k
        x, y = pose
        result = c.lockstep(x, y)
        self.command = (result.vx, result.vy)
        self._command.put(codec.encode_command(CommandMsg(self.id, k, result.vx, result.vy)))
        # Where (1) puts this robot at (k + 1)T: what the world will also compute.
        nx, ny = predict(x, y, result.vx, result.vy, self.T, self.vmax)
        self._publish_state(k + 1, (k + 1) * self.T, nx, ny, 0.0, c.shared)

    def _publish_state(
        self, seq: int, t: float, x: float, y: float, late: float, shared: Any
    ) -> None:
        msg = StateMsg(
            id=self.id,
            seq=seq,
            t=t,
            x=x,
            y=y,
            vx=self.command[0],
            vy=self.command[1],
            shared=self.law_wire.to_wire(shared),
            late=late,
            rejected=self.all_rejected() or None,
            failsafe=self.failsafe is not None,
        )
        self._broadcast.put(self.law_wire.codec.encode(msg))

    def _sim_now(self) -> float:
        return (time.time() - self.wall0) * self.speed if self.wall0 else 0.0

    def _halt(self) -> None:
        """Command zero velocity."""
        self.command = (0.0, 0.0)
        with contextlib.suppress(Exception):  # the session may be going away
            self._command.put(codec.encode_command(CommandMsg(self.id, 0, 0.0, 0.0)))

    def _enter_failsafe(self, reason: str) -> None:
        self._halt()
        if self.failsafe != reason:
            self.failsafe = reason
            self.log.write({"kind": "failsafe", "t": self._sim_now(), "wall": time.time(),
                            "agent": self.id, "reason": reason})  # fmt: skip

    async def run_async(self) -> None:
        """The robot's own control loop at period T, until the world says stop."""
        await _first(self.started, self.stopped)
        if self.stopped.is_set():
            return
        # What the imports and the set-up made (≈ 30k objects, numpy's and Zenoh's among
        # them) lives as long as the process: out of the collector's sight, a full
        # collection walks only the run's own few thousand, not ≈ 8 ms of CPU more
        # (docs/scaling-runtime.md; none came in a 20 s run, some in a long one).
        gc.freeze()
        period = self.T / self.speed
        clock = self.clock
        k = clock.first_after(self._sim_now())  # 0, or the next sample of a restart
        while not self.stopped.is_set():
            scheduled = self.wall0 + clock.time(k) / self.speed
            # A plain timer: the task is cancelled when the robot stops.
            await asyncio.sleep(max(0.0, scheduled - time.time()))
            if self.stopped.is_set():
                return
            now = time.time()
            late = (now - scheduled) * self.speed
            t = (now - self.wall0) * self.speed
            if self._inbox is not None:
                for key, data in self._inbox.take():  # what the world sent since the last sample
                    self._on_deliveries(key, data, used_at=clock.time(k))
            self._async_step(k, t, now, late, period)
            k += 1
            if time.time() > self.wall0 + clock.time(k) / self.speed + period:
                k = clock.first_after(self._sim_now())  # fell more than a period behind: skip

    def _async_step(self, k: int, t: float, now: float, late: float, period: float) -> None:
        pose = self.pose
        if pose is None or now - self.pose_wall > FAILSAFE_PERIODS * period:
            if self.failsafe != "world lost":
                self._enter_failsafe("no pose")
            return
        if self.failsafe == "no pose":
            self.log.write({"kind": "recovered", "t": t, "agent": self.id})
            self.failsafe = None
        if self.failsafe is not None:
            return
        # The last fix carried forward with the velocity the world was applying.
        x = pose.x + pose.vx * max(0.0, t - pose.t)
        y = pose.y + pose.vy * max(0.0, t - pose.t)
        result = self.controller.sample(t, x, y)
        x, y = self.controller.position or (x, y)
        self.command = (result.vx, result.vy)
        # One message: the broadcast carries the command, and the world applies it.
        self._publish_state(k, t, x, y, late, self.controller.shared)

    async def watch_parent(self) -> None:
        """Stop if the launcher that started this process is gone."""
        parent = self.options.parent_pid
        if parent is None:
            return
        while not self.stopped.is_set():
            if os.getppid() != parent:
                self.log.write({"kind": "orphaned", "agent": self.id})
                self._give_up(EXIT_ORPHANED)
                return
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stopped.wait(), PARENT_CHECK)


async def _first(*events: asyncio.Event) -> None:
    waits = [asyncio.ensure_future(e.wait()) for e in events]
    try:
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waits:
            w.cancel()


async def _fetch_setup(bridge: Bridge, keys: Keys, robot: int, timeout: float) -> Setup:
    """Wait for the world's token, then ask it for this robot's setup."""
    world = asyncio.Event()
    bridge.watch_liveliness(keys.world_alive, lambda _k, alive: world.set() if alive else None)
    deadline = time.monotonic() + timeout
    try:
        await asyncio.wait_for(world.wait(), timeout)
    except TimeoutError:
        raise AgentError(
            f"robot {robot}: no world on run {keys.run!r} within {timeout:g} s"
        ) from None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AgentError(f"robot {robot}: the world did not answer its setup query")
        for reply in await bridge.query(keys.setup(robot), min(2.0, left)):
            try:
                return read_setup(reply, robot)
            except Rejected as exc:
                raise AgentError(f"robot {robot}: unusable setup from the world ({exc})") from None


class Host:
    """The robots of one process: a signal stops every one, wherever it is.

    A robot still waiting for its setup has no `Agent` yet: its task is cancelled.
    """

    def __init__(self, short_slice: bool = False) -> None:
        self.short_slice = short_slice  # whether Linux gave the loop's thread a short slice
        self.agents: list[Agent] = []
        self.waiting: dict[int, asyncio.Task[int]] = {}  # robot -> its task, before setup
        self.signalled: str | None = None

    def adopt(self, agent: Agent) -> None:
        """Take charge of a robot that is set up (stopped at once after a signal)."""
        self.waiting.pop(agent.id, None)
        self.agents.append(agent)
        if self.signalled is not None:
            agent.stop(self.signalled)

    def stop(self, reason: str) -> None:
        """Stop every robot (a signal, or one of them failed)."""
        self.signalled = self.signalled or reason
        for agent in self.agents:
            if not agent.stopped.is_set():
                agent.stop(reason)
        for task in self.waiting.values():
            task.cancel()


async def run_robots(options: Sequence[AgentOptions]) -> int:
    """Run several robots in this process until the world stops them; the exit code.

    The first robot that ends with an error or a non-zero code stops the others.

    Raises:
        AgentError: a robot could not start (the first one's message).
        TransportError: a robot's session failed.
    """
    # The loop's thread wakes at each sample for well under a millisecond: with a short
    # slice it runs at once, before threads that ask for the default (agents.slice).
    # Asked before any session opens: Zenoh's threads, started later, inherit it.
    host = Host(short_slice=request_short_slice())
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, host.stop, f"signal {sig.name}")
    tasks = {o.robot: asyncio.ensure_future(run_agent(o, host)) for o in options}
    host.waiting.update(tasks)
    failure: BaseException | None = None
    code = EXIT_OK
    try:
        pending = set(tasks.values())
        while pending:
            done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task.cancelled():
                    continue
                error = task.exception()
                if error is not None or task.result() != EXIT_OK:
                    failure = failure or error
                    code = code or (task.result() if error is None else EXIT_OK)
                    host.stop("a robot of this process failed")
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    if failure is not None:
        raise failure
    return code


async def run_agent(options: AgentOptions, host: Host) -> int:
    """Run one robot of `host`'s process until the world stops it; returns its exit code."""
    log_path = None
    if options.log_dir is not None:
        log_path = options.log_dir / f"{LOG_PREFIX}{options.robot}.msgpack"
        try:
            options.log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise AgentError(
                f"--log-dir {options.log_dir}: cannot make it ({exc.strerror})"
            ) from None
    log = AgentLog(log_path)
    log.write({"kind": "start", "agent": options.robot, "pid": os.getpid(), "wall": time.time(),
               "short_slice": host.short_slice})  # fmt: skip
    keys = Keys(options.run)
    agent: Agent | None = None
    reason = "stopped"
    try:
        endpoints = client(
            *options.connect, timeout=options.setup_timeout, security=options.security
        )
        async with open_bridge(endpoints) as bridge:
            setup = await _fetch_setup(bridge, keys, options.robot, options.setup_timeout)
            agent = Agent(options, setup, bridge, log)
            host.adopt(agent)
            agent.wire()
            bridge.declare_token(keys.agent_alive(options.robot))
            tasks = [asyncio.ensure_future(agent.watch_parent())]
            if setup.mode == "async":
                tasks.append(asyncio.ensure_future(agent.run_async()))
            try:
                await agent.stopped.wait()
            finally:
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
            reason = agent.failsafe or "stopped"
            return agent.exit_code
    except (AgentError, TransportError) as exc:
        reason = str(exc)
        log.write({"kind": "error", "message": str(exc)})
        raise
    except asyncio.CancelledError:  # its host stopped it before it was set up
        reason = host.signalled or "cancelled"
        raise
    finally:
        end: dict[str, Any] = {"kind": "end", "agent": options.robot, "reason": reason}
        if agent is not None:
            end["rejected"] = agent.all_rejected()
            end["latency"] = agent.latencies
            end["arrivals"] = agent.arrivals
            end["late_arrivals"] = agent.late_arrivals
        log.write(end)
        log.close()
