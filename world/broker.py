"""The world broker: ground truth, range-limited delivery and the clock of a launched run.

It is the Zenoh hub every agent connects to. It owns the robots' true positions,
integrates (1) with each robot's last command, tells each robot its own pose, and hands
each broadcast only to the robots within r of the sender (through a `Channel`).

- lockstep: pose(0) to all -> every broadcast(0); then step k is deliveries(k) (with
  each robot's own p(kT)) -> every command(k) and broadcast(k + 1) -> integrate. The
  messages carry exactly what `sim` passes in memory, so the trajectories are the same;
  each broadcast's position for step k + 1 is checked against the world's. A robot that
  does not answer within `step_timeout` stops the run with its id.
- async: simulated time runs at `speed` x wall clock; positions follow each robot's
  last command (zero-order hold). A broadcast's fate is decided when it arrives: every
  robot in range of its sender then gets it. Each robot gets one message a period, a
  quarter period before its sample: its pose (and the velocity the world applies) and
  the broadcasts that reached it since the last one. A neighbour's message is used at
  the first sample at least T/2 after it was sent (agents.neighbours), so holding it
  until then changes nothing the law sees and saves the robot a message per neighbour.
  The world's work is done for many robots at once: the broadcasts are taken from Zenoh
  every TAKE_PERIOD T and relayed together (one time for all; who is in range from the
  pairs within r + 2 vmax T found at most a period ago, tested exactly, since no robot
  is faster than vmax; every link's fate at once, `Channel.send_many`; a copy the
  channel delays waits in one heap until due), and the robots' ticks wait in one heap
  and go out in slots of TAKE_PERIOD T, one wake-up a slot.

Everything it sees goes to the same log as `sim`, plus every delivery decision.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import heapq
import json
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from zenform.agents.clock import SampleClock
from zenform.agents.setup import Clock, Engine, Setup, encode_setup
from zenform.transport import codec
from zenform.transport.bridge import Bridge, Inbox, Publisher, open_bridge
from zenform.transport.codec import ControlMsg, PoseMsg, RejectCounter, StateMsg
from zenform.transport.keys import Keys, robot_of
from zenform.transport.refusals import RefusalTap
from zenform.transport.security import rate_limits
from zenform.transport.session import INSECURE, Security, hub
from zenform.world.asyncworld import TICK_LEAD, InRange, RunResult, ZeroOrderHold, decide
from zenform.world.channel import Channel, Decisions, PerfectChannel
from zenform.world.errors import BrokerError
from zenform.world.initial import InitialConditions
from zenform.world.kinematics import integrate
from zenform.world.laws import Robots
from zenform.world.runlog import FULL_LOG, LogPolicy, LogWriter, pose_record
from zenform.world.spatial import neighbourhoods
from zenform.world.tracking import Tracker

START_LEAD = 0.5  # wall s between the start announcement and simulated time 0
STATUS_PERIOD = 1.0  # wall s between progress reports
MAX_BATCH = 2000  # deliveries per message to one robot
PARENT_CHECK = 0.5  # wall s between checks that the launcher is still there
RATE_SLACK = 3.0  # x a robot's sample rate: the messages a second it may send
RATE_BURST = 10.0  # messages a robot may send at once before the rate applies
ROBOTS_GONE_GRACE = 3.0  # wall s every robot may be gone (a restart) before the run ends
TAKE_PERIOD = 0.02  # x T: how often the world takes the broadcasts that arrived (async)
BROADCAST_INBOX = 1 << 16  # broadcasts held for the world between two takes (async)
TAKE_MAX = 256  # broadcasts relayed per take: under a flood the ticks still go out


@dataclass(frozen=True)
class BrokerSettings:
    """Everything the broker needs; built from a config by the launcher's CLI.

    Attributes:
        run: the run's name in its key expressions.
        mode: ``"lockstep"`` or ``"async"``.
        robots: the law, bound to its parameters (`world.laws`; told to each robot at
            setup, with which robot runs it).
        r: communication radius, m.
        initial: the initial conditions.
        duration: simulated seconds to run at most.
        stop_when_formed: stop once formed within `final_tolerance`, all in stage two.
        final_tolerance: formation error that counts as finished, m.
        speed: simulated seconds per wall second (async).
        metric_period: simulated seconds between formation-error evaluations.
        step_timeout: wall seconds to wait for a robot before stopping the run.
        start_timeout: wall seconds to wait for every robot to come up.
        listen: the endpoints of the hub.
        log_path: the run log, or None.
        log_policy: which periodic records the log keeps.
        stride: keep every stride-th sample for the trajectory plot.
        clocks: each robot's sampling clock (async); empty = all aligned at period T.
        engine: what runs the law in the agents (sent at setup): ``"fast"``, its
            compiled mirror (agents.fastlaw, bit for bit), or ``"reference"``.
        security: the hub's authentication, access control and TLS.
        count_refusals: count what the hub refused from Zenoh's log (`RefusalTap`).
        parent_pid: end the run (reason ``orphaned``) once this process (the
            launcher) is gone, or None.
        rate_limit: drop a robot's messages beyond `RATE_SLACK` x its sample rate
            (async); off only to measure the relay's own throughput (bench/relay.py).
    """

    run: str
    mode: Literal["lockstep", "async"]
    robots: Robots
    r: float
    initial: InitialConditions
    duration: float
    stop_when_formed: bool
    final_tolerance: float
    speed: float
    metric_period: float
    step_timeout: float
    start_timeout: float
    listen: tuple[str, ...]
    log_path: Path | None = None
    log_policy: LogPolicy = FULL_LOG
    stride: int = 1
    clocks: tuple[SampleClock, ...] = ()
    engine: Engine = "reference"
    security: Security = INSECURE
    count_refusals: bool = False
    parent_pid: int | None = None
    rate_limit: bool = True

    def clock(self, robot: int) -> SampleClock:
        """Robot `robot`'s sampling clock."""
        return self.clocks[robot] if self.clocks else SampleClock(robot, self.robots.T)


@dataclass
class _Pending:
    """Answers still to come in the current lockstep phase: (robot, kind) pairs."""

    waiting: set[tuple[int, str]] = field(default_factory=set)
    done: asyncio.Event = field(default_factory=asyncio.Event)

    def expect(self, answers: list[tuple[int, str]]) -> None:
        self.waiting = set(answers)
        self.done.clear()

    def answer(self, robot: int, kind: str) -> bool:
        if (robot, kind) not in self.waiting:
            return False
        self.waiting.discard((robot, kind))
        if not self.waiting:
            self.done.set()
        return True


Status = Callable[[dict[str, Any]], None]


class Broker:
    """One run of the world; `run()` it inside an event loop.

    Args:
        settings: what to run.
        channel: the delivery decisions (fault-free by default).
        status: called about once a second with the snapshot (progress display).
    """

    def __init__(
        self,
        settings: BrokerSettings,
        channel: Channel | None = None,
        status: Status | None = None,
    ) -> None:
        self.s = settings
        self.channel = channel if channel is not None else PerfectChannel(settings.initial.n)
        self.status = status
        self.keys = Keys(settings.run)
        ic = settings.initial
        self.n = ic.n
        law = self.law = settings.robots
        self.T = law.T
        self.motion = ZeroOrderHold(ic.positions, law.vmax)  # the ground truth
        self.in_range = InRange(settings.r, law.vmax, law.T)
        self.shared: list[Any] = [law.initial_shared(i, ic) for i in range(self.n)]
        self._decode = law.wire.codec.decode
        self._from_wire = law.wire.from_wire
        self.rejected = RejectCounter()
        self.agent_rejected: dict[int, dict[str, int]] = {}
        self.alive: set[int] = set()
        self.ever_alive: set[int] = set()
        self.log = (
            LogWriter(settings.log_path, settings.log_policy)
            if settings.log_path is not None
            else None
        )
        self.tracker = law.tracker(self.log, settings.stride)
        self.k = 0
        self.t = 0.0
        self.error: BrokerError | None = None
        self.wall_seconds = 0.0  # wall time from the start of stepping to the end
        self._stop = asyncio.Event()
        self._stop_reason = "interrupted"
        self._everyone = asyncio.Event()
        self._bridge: Bridge | None = None
        self._poses: list[Publisher] = []
        self._deliveries: list[Publisher] = []
        # lockstep
        self._phase = ""
        self._pending = _Pending()
        self._raw: list[bytes] = [b""] * self.n
        self._said: list[tuple[float, float]] = [(0.0, 0.0)] * self.n  # broadcast positions
        self._commands = np.zeros((self.n, 2))
        # async
        self._wall0 = 0.0
        self._last_now = 0.0  # `_now`: simulated time never goes back
        self._clocks = [settings.clock(i) for i in range(self.n)]
        self._batches: list[list[tuple[int, bytes]]] = [[] for _ in range(self.n)]
        self._delayed: list[tuple[float, int, int, tuple[int, bytes]]] = []  # `_release`
        self._delayed_order = 0  # ties of `_delayed` go in the order they were decided
        self._key_robot: dict[str, int] = {}  # every robot's broadcast key, once seen
        self._broadcasts: Inbox | None = None  # async: taken by `_take_broadcasts`
        self._decisions = Decisions()
        self._last_step_t: list[float | None] = [None] * self.n
        self._latest: dict[int, tuple[Any, ...]] = {}
        self._logged_rejections: dict[str, int] = {}
        self._tokens = [RATE_BURST] * self.n  # each robot's message allowance (`_within_rate`)
        self._filled: list[float | None] = [None] * self.n
        self._refill = [  # tokens a wall second: RATE_SLACK x the robot's sample rate
            RATE_SLACK * settings.speed / (c.T * (1.0 + c.rate)) for c in self._clocks
        ]

    # ------------------------------------------------------------------ public

    @property
    def positions(self) -> np.ndarray:
        """Every robot's true position at the last time the world advanced to, (n, 2) m."""
        return self.motion.positions

    def stop(self, reason: str = "interrupted") -> None:
        """Ask the run to end at the next opportunity (SIGINT/SIGTERM call this)."""
        self._stop_reason = reason
        self._stop.set()

    async def run(self, ready: Callable[[], None] | None = None) -> RunResult[Tracker]:
        """Serve the run until it ends; `ready` is called once the hub listens."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.stop)
        reason = "error"
        tap = RefusalTap() if self.s.count_refusals else None
        if tap is not None:
            tap.start()
        watch = asyncio.ensure_future(self._watch_parent())
        try:
            async with open_bridge(hub(*self.s.listen, security=self._security())) as bridge:
                self._bridge = bridge
                self._declare(bridge)
                if self.log is not None:
                    self.log.flush()
                if ready is not None:
                    ready()
                control = bridge.publisher(self.keys.control, drop=False)
                try:
                    await self._wait_for_everyone()
                    started = time.perf_counter()
                    if self.s.mode == "lockstep":
                        reason = await self._lockstep()
                    else:
                        reason = await self._async(control)
                    self.wall_seconds = time.perf_counter() - started
                except BrokerError as exc:
                    self.error = exc
                    reason = "error"
                finally:
                    self._stop.set()  # robots leaving now is the end, not a failure
                    control.put(codec.encode_control(ControlMsg("stop", reason=reason)))
        finally:
            watch.cancel()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            self._finish_log(reason)
            if tap is not None:
                tap.stop()
        return RunResult(
            steps=self.k,
            t=self.t,
            positions=self.positions.copy(),
            shared=list(self.shared),
            tracker=self.tracker,
            reason=reason,
            rejected=self.all_rejected(),
            error=str(self.error) if self.error is not None else None,
            wall_seconds=self.wall_seconds,
            refused=tap.counts() if tap is not None else None,
        )

    def _security(self) -> Security:
        """The hub's security, with Zenoh's per-robot rate limit when it is on (async)."""
        if self.s.mode != "async" or not self.s.rate_limit:
            return self.s.security
        shortest = min(self.s.clock(i).T * (1.0 + self.s.clock(i).rate) for i in range(self.n))
        max_hz = RATE_SLACK * self.s.speed / shortest
        return dataclasses.replace(
            self.s.security, downsampling=json.dumps(rate_limits(self.keys, max_hz))
        )

    async def _watch_parent(self) -> None:
        """End the run if the launcher that started this world is gone (kill -9)."""
        parent = self.s.parent_pid
        if parent is None:
            return
        while os.getppid() == parent:
            await asyncio.sleep(PARENT_CHECK)
        self.stop("orphaned")

    def all_rejected(self) -> dict[str, int]:
        """Messages rejected so far by the world and by every agent, by reason."""
        total: collections.Counter[str] = collections.Counter(self.rejected.counts)
        if self._bridge is not None:
            total.update(self._bridge.rejected.counts)
        for counts in self.agent_rejected.values():
            total.update(counts)
        return {k: v for k, v in sorted(total.items()) if v}

    def snapshot(self) -> dict[str, Any]:
        """The state of the run now: what the snapshot queryable answers."""
        measured = self.tracker.measured_at >= 0
        return {
            "mode": self.s.mode,
            "n": self.n,
            "k": self.k,
            "t": self.t,
            "duration": self.s.duration,
            **self.law.snapshot(self.shared),
            "error": self.tracker.error if measured else None,
            "formed": self.tracker.formed,
            "alive": len(self.alive),
            "sent": self.tracker.sent,
            "delivered": self.tracker.delivered,
            "dropped": self.tracker.dropped,
            "rejected": sum(self.all_rejected().values()),
            "positions": self.positions.tolist(),
        }

    # ------------------------------------------------------------------ wiring

    def _declare(self, bridge: Bridge) -> None:
        keys = self.keys
        if self.s.mode == "lockstep":  # step 0 only; async poses ride on the ticks
            self._poses = [bridge.publisher(keys.pose(i), drop=False) for i in range(self.n)]
        self._deliveries = [
            bridge.publisher(keys.deliveries(i), drop=self._droppable) for i in range(self.n)
        ]
        if self.s.mode == "async":
            # Held in Zenoh, taken every TAKE_PERIOD T and before each tick: no Python on
            # Zenoh's receiving threads, one wake-up a take rather than one a message.
            self._broadcasts = bridge.inbox(
                keys.all_broadcasts, codec.MAX_STATE_BYTES, BROADCAST_INBOX
            )
        else:
            bridge.subscribe(keys.all_broadcasts, self._on_broadcast, codec.MAX_STATE_BYTES)
        bridge.subscribe(keys.all_commands, self._on_command, codec.MAX_SMALL_BYTES)
        bridge.watch_liveliness(keys.all_agents_alive, self._on_liveliness)
        bridge.answer(keys.all_setups, self._on_setup)
        bridge.answer(keys.snapshot, lambda _key: codec.encode_map(self.snapshot()))
        bridge.declare_token(keys.world_alive)

    @property
    def _droppable(self) -> bool:
        # Lockstep messages must arrive (a lost one stalls the step); async state streams
        # must never stall the broker behind a slow robot.
        return self.s.mode == "async"

    def _robot(self, key: str) -> int | None:
        robot = robot_of(key)
        if robot is None or not 0 <= robot < self.n:
            self.rejected.add("unknown_id")
            return None
        return robot

    def _on_setup(self, key: str) -> bytes | None:
        robot = self._robot(key)
        if robot is None:
            return None
        clock = self.s.clock(robot)
        setup = Setup(
            id=robot,
            mode=self.s.mode,
            law=self.law.setup(robot, self.s.initial),
            variant=self.law.variant,
            engine=self.s.engine,
            phase=clock.phase,
            clock=Clock(clock.rate, clock.jitter, clock.key),
            speed=self.s.speed,
            wall0=self._wall0,  # a robot restarted during the run joins at once, at its next sample
        )
        return encode_setup(setup)

    def _on_liveliness(self, key: str, alive: bool) -> None:
        robot = self._robot(key)
        if robot is None:
            return
        if alive:
            self.alive.add(robot)
            self.ever_alive.add(robot)
            if len(self.alive) == self.n:
                self._everyone.set()
            return
        self.alive.discard(robot)
        if self.log is not None:
            self.log.write({"kind": "lost", "t": self.t, "agent": robot})
        if self.s.mode == "lockstep" and self.ever_alive == set(range(self.n)):
            gone = f"robot {robot} is gone (its liveliness token vanished)"
            self._fail(BrokerError(gone, (robot,)))
        else:
            t = self._now()
            self.motion.advance_to(t)
            self.motion.hold(robot, t, 0.0, 0.0)  # a robot whose process died stops where it is
            if not self.alive and self._everyone.is_set():
                asyncio.get_running_loop().call_later(ROBOTS_GONE_GRACE, self._all_gone, self.t)

    def _all_gone(self, t: float) -> None:
        """Every robot left during the run and none came back: nothing is left to run."""
        if self.alive or self._stop.is_set():
            return
        self._fail(BrokerError(f"every robot left the run by t = {t:.1f} s, before it ended"))

    def _fail(self, error: BrokerError) -> None:
        if self.error is None:
            self.error = error
        self._stop_reason = "error"
        self._stop.set()
        self._pending.done.set()

    async def _wait_for_everyone(self) -> None:
        try:
            await asyncio.wait_for(self._wait_event(self._everyone), self.s.start_timeout)
        except TimeoutError:
            missing = tuple(sorted(set(range(self.n)) - self.alive))
            raise BrokerError(
                f"robots {_ids(missing)} did not come up within {self.s.start_timeout:g} s",
                missing,
            ) from None
        if self.error is not None:
            raise self.error

    async def _wait_event(self, event: asyncio.Event) -> None:
        """Wait for `event` or for a stop, whichever comes first."""
        stop = asyncio.ensure_future(self._stop.wait())
        wanted = asyncio.ensure_future(event.wait())
        try:
            await asyncio.wait({stop, wanted}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
            wanted.cancel()

    # ------------------------------------------------------------------ lockstep

    async def _lockstep(self) -> str:
        s = self.s
        steps = max(1, math.ceil(s.duration / self.T - 1e-9))
        metric_every = max(1, round(s.metric_period / self.T))
        last_status = time.monotonic()
        # k = 0: each robot learns p(0) and answers with its broadcast of step 0. From then
        # on one round trip a step: deliveries(k) with the robot's own p(kT) -> its
        # command(k) and its broadcast of step k + 1 (its variables and p((k+1)T)).
        await self._phase_round("broadcast", self._publish_poses, with_broadcast=True)
        while True:
            if self.k > 0 and (self.k % metric_every == 0 or self.k == steps):
                self.tracker.measure(self.k, self.t, self.positions, self.shared)
                if self._finished(self.t):
                    return "formed"
            if self.k >= steps:
                return "duration"
            if self._stop.is_set():
                return self._stop_reason
            links = neighbourhoods(self.positions, s.r)
            self.tracker.observe(self.k, self.t, self.positions, self.shared, links)
            senders, start = links.senders.tolist(), links.start.tolist()
            raw, positions = list(self._raw), self.positions.tolist()

            def deliver(
                senders: list[int] = senders,
                start: list[int] = start,
                raw: list[bytes] = raw,
                positions: list[list[float]] = positions,
            ) -> None:
                for i in range(self.n):
                    batch = [(j, raw[j]) for j in senders[start[i] : start[i + 1]]]
                    payload = codec.encode_delivery(i, self.k, self.t, batch, pose=positions[i])
                    self._deliveries[i].put(payload)

            await self._phase_round("command", deliver, with_broadcast=True)
            self.k += 1
            self.t = self.k * self.T
            moved = integrate(self.positions, self._commands, self.T, self.law.vmax)
            self.motion.place(moved, self.t)
            self._check_predictions()
            if self.log is not None:
                self.log.flush()
            if self.status is not None and time.monotonic() - last_status >= STATUS_PERIOD:
                last_status = time.monotonic()
                self.status(self.snapshot())

    def _check_predictions(self) -> None:
        """Each broadcast of step k + 1 carries where its robot said it would be: check it."""
        for i, (x, y) in enumerate(self.positions.tolist()):
            if (x, y) != self._said[i]:
                self._fail(
                    BrokerError(
                        f"step {self.k}: robot {i} broadcast position {self._said[i]}, "
                        f"the world has it at {(x, y)}",
                        (i,),
                    )
                )

    def _publish_poses(self) -> None:
        for i, (x, y) in enumerate(self.positions.tolist()):
            self._poses[i].put(codec.encode_pose(PoseMsg(i, self.k, self.t, x, y)))

    async def _phase_round(
        self, phase: str, send: Callable[[], None], with_broadcast: bool = False
    ) -> None:
        """Send one phase's messages and wait for every robot's answers.

        The "broadcast" phase waits for each robot's broadcast, the "command" phase for
        its command and (with_broadcast) its next broadcast.
        """
        self._phase = phase
        answers = [(i, phase) for i in range(self.n)]
        if phase == "command" and with_broadcast:
            answers += [(i, "broadcast") for i in range(self.n)]
        self._pending.expect(answers)
        send()
        try:
            await asyncio.wait_for(self._wait_event(self._pending.done), self.s.step_timeout)
        except TimeoutError:
            missing = tuple(sorted({i for i, _ in self._pending.waiting}))
            kinds = " and ".join(sorted({kind for _, kind in self._pending.waiting}))
            raise BrokerError(
                f"step {self.k}: no {kinds} from robots {_ids(missing)} "
                f"within {self.s.step_timeout:g} s",
                missing,
            ) from None
        finally:
            self._phase = ""
        if self.error is not None:
            raise self.error
        if self._pending.waiting and self._stop.is_set():
            raise BrokerError(f"step {self.k}: stopped while waiting for robots")

    def _finished(self, t: float) -> bool:
        return self.s.stop_when_formed and self.tracker.finished(
            t, self.s.final_tolerance, self.shared
        )

    # ------------------------------------------------------------------ inbound

    def _decode_state(self, key: str, data: bytes, now: float) -> StateMsg | None:
        """The broadcast `data` on `key`, received at `now` (monotonic s), or None."""
        robot = self._key_robot.get(key)
        if robot is None:
            robot = self._robot(key)
            if robot is None:
                return None
            self._key_robot[key] = robot
        if not self._within_rate(robot, now):
            return None
        msg = codec.decode_counted(self._decode, self.rejected, data, robot, self.n)
        if msg is not None and msg.rejected is not None:
            self.agent_rejected[robot] = dict(msg.rejected)
        return msg

    def _on_broadcast(self, key: str, data: bytes) -> None:
        """A broadcast in a lockstep phase (async ones are taken: `_take_broadcasts`)."""
        msg = self._decode_state(key, data, time.monotonic())
        if msg is None:
            return
        # step 0's broadcast in the first phase; step k + 1's with command(k)
        expected = self.k if self._phase == "broadcast" else self.k + 1
        if self._phase == "" or msg.seq != expected:
            self.rejected.add("stale")
            return
        if self._pending.answer(msg.id, "broadcast"):
            self._raw[msg.id] = data
            self._said[msg.id] = (msg.x, msg.y)
            self.shared[msg.id] = self._from_wire(msg.shared)

    def _on_command(self, key: str, data: bytes) -> None:
        robot = self._robot(key)
        if robot is None or not self._within_rate(robot, time.monotonic()):
            return
        msg = codec.decode_counted(codec.decode_command, self.rejected, data, robot, self.n)
        if msg is None:
            return
        if self.s.mode == "lockstep":
            if self._phase != "command" or msg.k != self.k:
                self.rejected.add("stale")
                return
            if self._pending.answer(msg.id, "command"):
                self._commands[msg.id] = msg.vx, msg.vy
            return
        t = self._now()
        self.motion.advance_to(t)
        self.motion.hold(msg.id, t, msg.vx, msg.vy)

    def _within_rate(self, robot: int, now: float) -> bool:
        """Whether a message of `robot` at `now` (monotonic s) is within its allowance.

        A token bucket (async): a robot sends one broadcast a sample; one that sends far
        more (a flood, or garbage) has the excess dropped before it is decoded, counted
        as ``rate``, so that the world's time goes to the others.
        """
        if self.s.mode != "async" or not self.s.rate_limit:
            return True  # lockstep: the phases already refuse what was not asked for
        filled = self._filled[robot]
        tokens = self._tokens[robot]
        if filled is not None:
            tokens += (now - filled) * self._refill[robot]
        self._filled[robot] = now
        if tokens < 1.0:
            self._tokens[robot] = tokens
            self.rejected.add("rate")
            return False
        self._tokens[robot] = min(RATE_BURST, tokens) - 1.0
        return True

    # ------------------------------------------------------------------ async

    def _now(self) -> float:
        """Simulated time now (async), s; never earlier than the last time asked."""
        if self._wall0 == 0.0:
            return 0.0
        # the wall clock may step back (NTP): the world's time may not
        self._last_now = max(self._last_now, (time.time() - self._wall0) * self.s.speed)
        return self._last_now

    def _relay(self, msgs: list[StateMsg], datas: list[bytes]) -> None:
        """Deliver broadcasts, taken together, to every robot in range of each sender now.

        One time for all of them (they were taken at once); their senders' commands are
        held from then, in order. Who is in range, each link's fate and the batches they
        go to are found for all the broadcasts at once.
        """
        t = self._now()
        self.motion.advance_to(t)
        self._release(t)  # what was due before these go first, as it came first
        items = []
        for msg, data in zip(msgs, datas, strict=True):
            i = msg.id
            if msg.failsafe:
                self.motion.hold(i, t, 0.0, 0.0)
            else:
                self.motion.hold(i, t, msg.vx, msg.vy)  # the broadcast carries its command
            self._latest[i] = msg.shared  # the law's broadcast when a sample needs it
            self._timing(msg, t)
            items.append((i, data))
        senders = np.fromiter((msg.id for msg in msgs), dtype=np.intp, count=len(msgs))
        seqs = np.fromiter((msg.seq for msg in msgs), dtype=np.int64, count=len(msgs))
        sent = np.fromiter((msg.t for msg in msgs), dtype=float, count=len(msgs))
        which, receivers = self.in_range.links(self.positions, senders, t)
        decisions = self._decisions if self.log is not None else None
        broadcasts = (senders, seqs, sent)
        fates = decide(self.channel, self.tracker, decisions, broadcasts, which, receivers)
        # the delay counts from the sample: the hop to the world took some of it
        due = sent[fates.broadcast] + fates.delays
        now = due <= t
        batches = self._batches
        for j, b in zip(fates.receivers[now].tolist(), fates.broadcast[now].tolist(), strict=True):
            batches[j].append(items[b])
        if not now.all():
            later = ~now
            for when, j, b in zip(
                due[later].tolist(),
                fates.receivers[later].tolist(),
                fates.broadcast[later].tolist(),
                strict=True,
            ):
                self._delayed_order += 1
                heapq.heappush(self._delayed, (when, self._delayed_order, j, items[b]))

    def _release(self, t: float) -> None:
        """Put every delayed delivery due by t in its receiver's batch, in order."""
        delayed = self._delayed
        while delayed and delayed[0][0] <= t:
            _, _, receiver, item = heapq.heappop(delayed)
            # Held until the receiver's next tick: one message per robot per period,
            # and everything sent at least T/2 before a sample is there by that sample.
            self._batches[receiver].append(item)

    def _timing(self, msg: StateMsg, t: float) -> None:
        previous = self._last_step_t[msg.id]
        self._last_step_t[msg.id] = msg.t
        if (
            self.log is not None
            and previous is not None
            and self.log.policy.keeps_decisions(msg.seq)
        ):
            self.log.write(
                {
                    "kind": "timing",
                    "t": msg.t,
                    "agent": msg.id,
                    "k": msg.seq,
                    "interval": msg.t - previous,
                    "lateness": msg.late,
                    "received": t,
                }
            )
        if msg.failsafe and self.log is not None:
            self.log.write({"kind": "failsafe", "t": msg.t, "agent": msg.id, "reason": "no pose"})

    def _take_broadcasts(self) -> int:
        """Relay up to TAKE_MAX broadcasts that arrived since the last take (async)."""
        if self._broadcasts is None:
            return 0
        taken = self._broadcasts.take(TAKE_MAX)
        now = time.monotonic()
        msgs, datas = [], []
        for key, data in taken:
            msg = self._decode_state(key, data, now)
            if msg is not None:
                msgs.append(msg)
                datas.append(data)
        if msgs:
            self._relay(msgs, datas)
        return len(taken)

    async def _serve(self) -> None:
        """Take the broadcasts every TAKE_PERIOD T and send each robot's tick when due.

        One loop for every robot: the ticks wait in a heap by time, not in a timer each,
        and go out in slots of TAKE_PERIOD T: a robot's tick k goes out TICK_LEAD before
        its sample k, or at most TAKE_PERIOD T later (what it carries is then newer).
        """
        s = self.s
        take_every = TAKE_PERIOD * self.T  # simulated s
        ticks = [(self._tick_time(robot, 0), robot, 0) for robot in range(self.n)]
        heapq.heapify(ticks)
        while True:
            more = self._take_broadcasts() == TAKE_MAX
            now = (time.time() - self._wall0) * s.speed  # before the start too: negative
            due: list[tuple[int, int]] = []
            while ticks[0][0] <= now:
                _, robot, k = ticks[0]
                heapq.heapreplace(ticks, (self._tick_time(robot, k + 1), robot, k + 1))
                due.append((robot, k))
            if due:
                self._tick(due)
            if more:  # behind: go on at once, the ticks going out between takes
                await asyncio.sleep(0.0)
                continue
            # the next slot's end that holds a tick, or the next take: ticks go out in
            # slots of TAKE_PERIOD T, each at most that late, one wake-up for all of a slot
            slot = math.ceil(ticks[0][0] / take_every) * take_every
            wake = min(slot, now + take_every)
            await asyncio.sleep(max(0.0, self._wall0 + wake / s.speed - time.time()))

    def _tick_time(self, robot: int, k: int) -> float:
        """When robot's tick k goes out: TICK_LEAD before its sample k (simulated s)."""
        return max(0.0, self._clocks[robot].time(k) - TICK_LEAD * self.T)

    async def _async(self, control: Publisher) -> str:
        s, T = self.s, self.T
        self._wall0 = time.time() + START_LEAD
        control.put(codec.encode_control(ControlMsg("start", wall0=self._wall0, speed=s.speed)))
        serving = asyncio.ensure_future(self._serve())
        metric_every = max(1, round(s.metric_period / T))
        next_sample = 0  # index of the next period T to log
        last_status = time.monotonic()
        try:
            while True:
                now = self._now()
                self.motion.advance_to(now)
                self.t = now
                while now >= next_sample * T:
                    self._sample(next_sample, now)
                    if next_sample > 0 and next_sample % metric_every == 0:
                        self.tracker.measure(next_sample, now, self.positions, self.shared)
                        if self._finished(now):
                            return "formed"
                    next_sample += 1
                    self.k = next_sample - 1
                if now >= s.duration or self._stop.is_set():
                    self._take_latest()
                    self.tracker.measure(self.k, now, self.positions, self.shared)
                    return "duration" if now >= s.duration else self._stop_reason
                if self.status is not None and time.monotonic() - last_status >= STATUS_PERIOD:
                    last_status = time.monotonic()
                    self.status(self.snapshot())
                wake = min(next_sample * T, s.duration)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), max(0.0, (wake - now) / s.speed))
        finally:
            serving.cancel()
            while self._take_broadcasts() == TAKE_MAX:  # the last ones: their rejection
                pass  # counts go in the summary

    def _tick(self, due: list[tuple[int, int]]) -> None:
        """Send each robot of `due` (robot, k) its pose and what reached it since its last."""
        t = self._now()
        self.motion.advance_to(t)
        self._release(t)
        robots = [robot for robot, _ in due]
        poses = self.positions[robots].tolist()
        velocities = self.motion.velocities[robots].tolist()
        for (robot, k), (x, y), v in zip(due, poses, velocities, strict=True):
            batch, self._batches[robot] = self._batches[robot], []
            if robot not in self.alive:
                continue
            dx, dy = self.channel.pose_noise(robot, k)
            pose = [x + dx, y + dy]
            publisher = self._deliveries[robot]
            publisher.put(
                codec.encode_delivery(robot, k, t, batch[:MAX_BATCH], pose=pose, velocity=v)
            )
            for at in range(MAX_BATCH, len(batch), MAX_BATCH):
                publisher.put(codec.encode_delivery(robot, k, t, batch[at : at + MAX_BATCH]))

    def _take_latest(self) -> None:
        """Bring every robot's variables up to its latest broadcast."""
        for i, shared in self._latest.items():
            self.shared[i] = self._from_wire(shared)
        self._latest.clear()

    def _sample(self, k: int, t: float) -> None:
        """Log one period: ground truth, latest variables, the period's decisions."""
        self._take_latest()
        self.tracker.observe(k, t, self.positions, self.shared)
        if self.log is None:
            return
        self.log.write(self._decisions.record(k, t))
        rejected = self.all_rejected()
        if rejected != self._logged_rejections:
            self._logged_rejections = rejected
            self.log.write({"kind": "rejected", "t": t, "reasons": rejected})
        self.log.flush()

    # ------------------------------------------------------------------ end

    def _finish_log(self, reason: str) -> None:
        if self.tracker.measured_at < 0:  # ended before the first metric period: measure once
            self.tracker.measure(self.k, self.t, self.positions, self.shared)
        if self.log is None:
            return
        self.log.write(pose_record(self.k, self.t, self.positions), always=True)
        rejected = self.all_rejected()
        if rejected:
            self.log.write({"kind": "rejected", "t": self.t, "reasons": rejected})
        end: dict[str, Any] = {"kind": "end", "steps": self.k, "final_time": self.t}
        end["reason"] = reason
        if self.error is not None:
            end["error"] = str(self.error)
        self.log.write(end)
        self.log.close()


def _ids(ids: tuple[int, ...]) -> str:
    return ", ".join(str(i) for i in ids)
