"""The event simulator: an asynchronous run in virtual time, deterministic, no processes.

It plays what `zenform launch` with `run.mode = "async"` does for real, event by event:
every robot samples on its own clock (agents.clock), runs the same controller as the
async agent (agents.controller) and broadcasts; the world integrates (1) with each
robot's last command held (zero-order hold), decides every delivery through the same
`Channel` as the broker, holds what reached a robot until its tick (its pose, the
velocity the world applies and those messages, `TICK_LEAD` periods before its sample),
and applies the nemesis schedule: robots killed (and restarted), paused, partitioned.
The world's ground truth, who hears a broadcast and the result are the broker's
(`world.asyncworld`); only the clock differs.

Same seed, same events, same floating-point operations: the same run, every time.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from zenform.agents.clock import SampleClock
from zenform.agents.controller import Variant
from zenform.agents.law import LawParams
from zenform.agents.neighbours import Heard
from zenform.world.asyncworld import TICK_LEAD, InRange, RunResult, ZeroOrderHold, decide
from zenform.world.channel import Channel, Decisions, PerfectChannel
from zenform.world.errors import WorldError
from zenform.world.initial import InitialConditions
from zenform.world.laws import RectangleRobots, Robot, Robots
from zenform.world.nemesis import Outage
from zenform.world.runlog import LogWriter
from zenform.world.spatial import neighbourhoods
from zenform.world.tracking import Scored, Tracker

# Event kinds, in the order they happen at equal times.
_OUTAGE, _PERIOD, _TICK, _ARRIVAL, _SAMPLE = range(5)


@dataclass(frozen=True)
class EventSettings:
    """What to run.

    Attributes:
        robots: the law, bound to its parameters (`world.laws`).
        r: communication radius, m.
        initial: the initial conditions.
        clocks: each robot's sampling clock.
        duration: simulated seconds to run at most.
        metric_period: simulated seconds between formation-error evaluations.
        stop_when_formed: stop once formed within `final_tolerance`, all in stage two.
        final_tolerance: formation error that counts as finished, m.
        outages: robots killed or paused, and when.
        stride: keep every stride-th period for the trajectory plot.
    """

    robots: Robots
    r: float
    initial: InitialConditions
    clocks: tuple[SampleClock, ...]
    duration: float
    metric_period: float
    stop_when_formed: bool
    final_tolerance: float
    outages: tuple[Outage, ...] = ()
    stride: int = 1

    @property
    def rectangle(self) -> RectangleRobots:
        """The paper's law, as the compiled engine needs it (it runs no other)."""
        if not isinstance(self.robots, RectangleRobots):
            raise WorldError("the compiled event engine runs the rectangle law only")
        return self.robots

    @property
    def law(self) -> LawParams:
        """The rectangle law's parameters (the compiled engine's)."""
        return self.rectangle.params

    @property
    def variant(self) -> Variant:
        """Which robot runs the rectangle law (the compiled engine's)."""
        return self.rectangle.variant


@dataclass
class _Robot:
    controller: Robot | None
    clock: SampleClock
    pose: tuple[float, float, float, float, float] | None = None  # t, x, y, vx, vy
    batch: list[Heard] = field(default_factory=list)
    paused: bool = False
    sampled: float | None = None  # time of its last sample


Progress = Callable[[float, Scored, list[Any], bool], None]


class EventSimulator:
    """One asynchronous run in virtual time; `run()` it.

    Args:
        settings: what to run.
        channel: the delivery decisions (fault-free by default).
        log: the run log, or None.
    """

    def __init__(
        self, settings: EventSettings, channel: Channel | None = None, log: LogWriter | None = None
    ) -> None:
        self.s = settings
        ic = settings.initial
        self.n = ic.n
        self.channel = channel if channel is not None else PerfectChannel(ic.n)
        self.log = log
        law = settings.robots
        self.T = law.T
        self.tracker = law.tracker(log, settings.stride)
        self.motion = ZeroOrderHold(ic.positions, law.vmax)
        self.in_range = InRange(settings.r, law.vmax, law.T)
        self.t = 0.0
        self.robots = [_Robot(self._controller(i), settings.clocks[i]) for i in range(self.n)]
        self.shared = [r.controller.shared for r in self.robots if r.controller]
        self._events: list[tuple[float, int, int, int, int, object]] = []
        self._order = 0
        self._decisions = Decisions()

    def _controller(self, i: int) -> Robot:
        return self.s.robots.robot(i, self.s.initial)

    def _push(self, t: float, kind: int, robot: int = -1, k: int = 0, data: object = None) -> None:
        self._order += 1
        heapq.heappush(self._events, (t, kind, self._order, robot, k, data))

    @property
    def positions(self) -> np.ndarray:
        """Every robot's true position at the last time the world advanced to, (n, 2) m."""
        return self.motion.positions

    # ------------------------------------------------------------------ the run

    def run(self, progress: Progress | None = None) -> RunResult[Tracker]:
        """Run until the duration, or until formed (if asked), or Ctrl-C."""
        s, T = self.s, self.T
        for i, r in enumerate(self.robots):
            self._push(max(0.0, r.clock.time(0) - TICK_LEAD * T), _TICK, i, 0)
            self._push(r.clock.time(0), _SAMPLE, i, 0)
        for outage in s.outages:
            self._push(outage.start, _OUTAGE, outage.robot, 0, ("down", outage))
            if outage.end is not None:
                self._push(outage.end, _OUTAGE, outage.robot, 0, ("up", outage))
        self._push(0.0, _PERIOD, -1, 0)
        metric_every = max(1, round(s.metric_period / T))
        reason = "duration"
        period = 0
        try:
            while self._events:
                t, kind, _, robot, k, data = heapq.heappop(self._events)
                if t > s.duration:
                    break
                self.t = t
                if kind == _PERIOD:
                    period = k
                    self._period(k, t)
                    if k > 0 and (k % metric_every == 0):
                        fit = self.tracker.measure(k, t, self.positions, self.shared)
                        if progress is not None:
                            progress(t, fit, self.shared, self.tracker.formed)
                        if self._finished(t):
                            reason = "formed"
                            break
                    self._push((k + 1) * T, _PERIOD, -1, k + 1)
                elif kind == _TICK:
                    self._tick(robot, k, t)
                elif kind == _SAMPLE:
                    self._sample(robot, k, t)
                elif kind == _ARRIVAL:
                    self.robots[robot].batch.append(data)  # type: ignore[arg-type]
                else:
                    self._outage(robot, t, *data)  # type: ignore[misc]
        except KeyboardInterrupt:
            reason = "interrupted"
        self.motion.advance_to(self.t)
        if reason == "duration":
            self.t = min(self.t, s.duration)
        if self.tracker.measured_at != period:
            self.tracker.measure(period, self.t, self.positions, self.shared)
        return RunResult(period, self.t, self.positions, list(self.shared), self.tracker, reason)

    def _finished(self, t: float) -> bool:
        return self.s.stop_when_formed and self.tracker.finished(
            t, self.s.final_tolerance, self.shared
        )

    # ------------------------------------------------------------------ events

    def _period(self, k: int, t: float) -> None:
        """Log one period: ground truth, latest variables, the period's decisions."""
        self.motion.advance_to(t)
        self.tracker.observe(k, t, self.positions, self.shared)
        if self.tracker.disconnected_at is None:
            if not neighbourhoods(self.positions, self.s.r).connected():
                self.tracker.disconnected_at = t
        if self.log is None:
            return
        self.log.write(self._decisions.record(k, t))
        self.log.flush()

    def _tick(self, i: int, k: int, t: float) -> None:
        """The world tells robot i its pose and hands it what reached it."""
        robot = self.robots[i]
        self._push(max(t, robot.clock.time(k + 1) - TICK_LEAD * self.T), _TICK, i, k + 1)
        if robot.controller is None:
            robot.batch.clear()
            return
        vx, vy = self.motion.velocities[i].tolist()
        x, y = self.motion.position(i, t)
        dx, dy = self.channel.pose_noise(i, k)
        robot.pose = (t, x + dx, y + dy, vx, vy)
        for msg in robot.batch:
            robot.controller.hear(msg)
        robot.batch.clear()

    def _sample(self, i: int, k: int, t: float) -> None:
        """Robot i samples: the law on its pose and table, its broadcast relayed."""
        robot = self.robots[i]
        self._push(max(t, robot.clock.time(k + 1)), _SAMPLE, i, k + 1)
        if robot.controller is None or robot.paused or robot.pose is None:
            return
        pt, px, py, pvx, pvy = robot.pose
        x, y = px + pvx * (t - pt), py + pvy * (t - pt)  # the fix carried to the sample
        result = robot.controller.sample(t, x, y)
        x, y = robot.controller.position or (x, y)
        self.motion.hold(i, t, result.vx, result.vy)
        self.motion.advance_to(t)  # who is in range now
        self.shared[i] = robot.controller.shared
        if (
            self.log is not None
            and robot.sampled is not None
            and self.log.policy.keeps_decisions(k)
        ):
            interval = t - robot.sampled
            self.log.write({"kind": "timing", "t": t, "agent": i, "k": k, "interval": interval,
                            "lateness": 0.0, "received": t})  # fmt: skip
        robot.sampled = t
        self._relay(Heard(i, k, t, x, y, result.vx, result.vy, self.shared[i]))

    def _relay(self, msg: Heard) -> None:
        """Hand one broadcast to the channel for every robot in range of its sender now."""
        sender = np.array([msg.id])
        which, receivers = self.in_range.links(self.positions, sender, msg.t)
        decisions = self._decisions if self.log is not None else None
        broadcast = (sender, np.array([msg.seq]), np.array([msg.t]))
        fates = decide(self.channel, self.tracker, decisions, broadcast, which, receivers)
        for j, delay in zip(fates.receivers.tolist(), fates.delays.tolist(), strict=True):
            if delay <= 0.0:
                self.robots[j].batch.append(msg)
            else:
                self._push(msg.t + delay, _ARRIVAL, j, 0, msg)

    def _outage(self, i: int, t: float, what: str, outage: Outage) -> None:
        robot = self.robots[i]
        if outage.kind == "pause":
            robot.paused = what == "down"  # the world holds its last command meanwhile
        elif what == "down":  # killed: the world stops it where it is
            robot.controller, robot.pose, robot.sampled = None, None, None
            robot.batch.clear()
            self.motion.hold(i, t, 0.0, 0.0)
        else:  # restarted: a fresh process, its setup from the world again
            robot.controller = self._controller(i)
            self.shared[i] = robot.controller.shared
        if self.log is not None:
            self.log.write({"kind": "nemesis", "t": t, "agent": i, "event": outage.kind,
                            "phase": what})  # fmt: skip
