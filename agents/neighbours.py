"""The neighbour table: which of its neighbours' messages a robot uses at a sample.

A broadcast sent at a neighbour's sample k carries its variables for sample k + 1, the
position it was at when it sampled and the velocity it then commanded. At its own sample
at time t a robot uses, from each neighbour, the latest message sent at least T/2
before t: the one meant for this sample. A message sent less than T/2 ago is meant for
the next sample (with aligned clocks the neighbours' broadcasts of this very sample race
with it). If none is that old, the newest stands in (a neighbour that just came into
range, or whose last message was late).

The position handed to the law is the neighbour's position at t, carried forward from
its newest message with the velocity it then commanded (the world holds that velocity
until the neighbour's next sample): with unsynchronised sampling this is what the
paper's p_j(kT) means at the robot's own sample, and the newest message is the one
carried forward the least and across no later change of velocity. With equal clocks and
no delay it is exactly what `sim` passes.

How long a message counts is the difference between the variants:

- paper: the paper's robot has no memory. A message sent 3T/2 or more ago is of a
  period that is over, and a neighbour not heard in the last period is no neighbour now.
- robust: a neighbour's messages count for `ttl` periods; its position is carried
  forward over all that time (`extrapolate`) the way the law moves a robot, and a
  message older than or equal to one already heard from that sender, by sequence
  number, is dropped (`dedup`). With `hold`, a neighbour silent for `HOLD_AFTER`
  periods is also `held`, at the position its last message gave, until `hold` periods
  past its ttl: for keep_connected only (docs/algorithm.md, "Holding a silent
  neighbour"). A held neighbour silent for `WITNESS_SILENCE` periods, or held past its
  ttl, is also `quiet`: keep_connected's witness of no link to a robot heard lately
  (docs/algorithm.md, "A quiet witness").

Carrying a position forward by its commanded velocity is exact for the period that
velocity is held, and badly wrong after: the law's command is a correction that lands
the robot on its target in one period (a share `gain` of it, with the rest left for
the next periods), plus the drift v0 l(psi). So the robust robot carries a stale
neighbour the way the law would move it if its target stayed put: the correction
decays by (1 - gain) a period, the drift goes on.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

from zenform.agents.state import Broadcast, NeighbourMsg

PAPER_WINDOW = 1.5  # periods: the paper's robot forgets a message this old
MEANT_AGE = 0.5  # periods: a message this old is meant for this sample
KEEP = 4  # messages kept per neighbour beyond the ttl's worth
# periods of silence after which a neighbour is also held where its last message put it
# (`hold`): long enough that a few lost messages do not make a live neighbour a held one,
# short enough that the prediction of a robot that died (one period of its last command,
# then the drift) has not yet led its neighbours out of its range
HOLD_AFTER = 3
# periods of silence after which a held neighbour is also `quiet`: keep_connected takes it
# as the witness of no link to a robot heard lately. Past every message's age under a
# delay of 2 T plus a jitter of T (the newest message is then up to 4 periods old: with
# HOLD_AFTER itself, delay-n30 at 0.2 s formed 0/30), short of the ttl
WITNESS_SILENCE = 8


@dataclass(frozen=True, slots=True)
class Heard:
    """One decoded broadcast of a neighbour (see transport.codec.StateMsg).

    Attributes:
        id: the sender.
        seq: its step number.
        t: when it sampled, s.
        x: where it was then, m.
        y: where it was then, m.
        vx: the velocity it commanded, m/s.
        vy: the velocity it commanded, m/s.
        shared: its variables for its next sample.
    """

    id: int
    seq: int
    t: float
    x: float
    y: float
    vx: float
    vy: float
    shared: Broadcast

    def seen(self, at: float | None = None, position: Heard | None = None) -> NeighbourMsg:
        """The law's view of this neighbour, its position carried forward to `at` (s).

        Args:
            at: the time to carry the position to; None takes it as sent.
            position: the message to take the position from (default this one).
        """
        p = position if position is not None else self
        x, y = p.x, p.y
        if at is not None:
            x, y = x + p.vx * (at - p.t), y + p.vy * (at - p.t)
        return NeighbourMsg(self.id, x, y, self.shared)

    def predicted(self, at: float, meant: Heard, T: float, v0: float, gain: float) -> NeighbourMsg:
        """The law's view of this neighbour at `at`, moved as the law would move it.

        Args:
            at: the time to carry the position to, s.
            meant: the message whose variables the law uses.
            T: the period, s.
            v0: the formation's speed, m/s.
            gain: the share of a correction made per period, in (0, 1].
        """
        dx, dy = carry(self.vx, self.vy, self.shared.psi, at - self.t, T, v0, gain)
        return NeighbourMsg(self.id, self.x + dx, self.y + dy, meant.shared)


def carry(
    vx: float, vy: float, psi: float, dt: float, T: float, v0: float, gain: float
) -> tuple[float, float]:
    """How far the law moves a robot in dt (s) after commanding (vx, vy), its target fixed.

    The command is the drift v0 l(psi) plus a share `gain` of the correction c to its
    target; each period makes `gain` of what is left of c.
    """
    drift_x, drift_y = v0 * math.cos(psi), v0 * math.sin(psi)
    ux, uy = vx - drift_x, vy - drift_y  # gain * c / T
    periods = max(0.0, dt) / T
    m = math.floor(periods)
    left = (1.0 - gain) ** m if m else 1.0
    share = (1.0 - left) / gain + left * (periods - m)  # in units of gain * c
    return drift_x * dt + ux * T * share, drift_y * dt + uy * T * share


@dataclass(frozen=True, slots=True)
class Memory:
    """How a robot keeps its neighbours' messages.

    Attributes:
        ttl: periods a message counts (the paper's robot: 1.5).
        extrapolate: carry positions forward to the sample time.
        dedup: drop a message not newer, by seq, than one already heard from its sender.
        hold: periods a sender whose messages all expired is still `held` (0: never).
        predict: past the paper's window, carry a position the way the rectangle law
            moves a robot (`Heard.predicted`); off, with its commanded velocity, as
            within the window (any other law: its broadcast has no psi).
    """

    ttl: float = PAPER_WINDOW
    extrapolate: bool = True
    dedup: bool = False
    hold: float = 0.0
    predict: bool = True


PAPER_MEMORY = Memory()


class NeighbourTable:
    """The messages heard from each neighbour, chosen per sample by send time.

    Args:
        period: the sampling period T, s.
        memory: how long and how messages count (default: the paper's robot).
        v0: the formation's speed, m/s (robust extrapolation).
        gain: the law's gain (robust extrapolation).
        reach: with `hold`, only a neighbour that stood within this distance of the
            robot when its last message was new is held, m (keep_connected holds its
            links within r minus twice the margin; a robot that left that range went
            away, it did not go silent).
    """

    def __init__(
        self,
        period: float,
        memory: Memory = PAPER_MEMORY,
        v0: float = 0.0,
        gain: float = 1.0,
        reach: float = math.inf,
    ) -> None:
        self.period = period
        self.memory = memory
        self.v0 = v0
        self.gain = gain
        self.reach = reach
        self._keep = KEEP + int(memory.ttl)
        self._heard: dict[int, collections.deque[Heard]] = {}
        self._newest_seq: dict[int, int] = {}
        self._held: dict[int, tuple[float, NeighbourMsg]] = {}  # sender: (until, where)
        self._near: dict[int, tuple[float, bool]] = {}  # sender: (its newest t, within reach)
        self.dropped = 0  # old or duplicate messages dropped (dedup)

    def put(self, msg: Heard) -> None:
        """Keep `msg` among its sender's latest messages."""
        if self.memory.dedup:
            newest = self._newest_seq.get(msg.id)
            if newest is not None and msg.seq <= newest:
                self.dropped += 1
                return
            self._newest_seq[msg.id] = msg.seq
        self._held.pop(msg.id, None)  # heard again: no longer silent
        heard = self._heard.get(msg.id)
        if heard is None:
            heard = self._heard[msg.id] = collections.deque(maxlen=self._keep)
        if not heard or heard[-1].t <= msg.t:
            heard.append(msg)
            return
        # overtaken by a later message (delays reorder them): keep the deque in send order
        if len(heard) == heard.maxlen:
            heard.popleft()
        at = len(heard)
        while at > 0 and heard[at - 1].t > msg.t:
            at -= 1
        heard.insert(at, msg)

    def at(self, t: float, x: float | None = None, y: float | None = None) -> list[NeighbourMsg]:
        """The neighbours for the sample at time t (s), by id; expired messages are forgotten.

        With `hold`, (x, y) is where the robot stands (m): each neighbour whose newest
        message is new since the last sample is marked within `reach` of it or not.
        """
        lo = t - self.memory.ttl * self.period
        hi = t - MEANT_AGE * self.period
        extrapolate = self.memory.extrapolate
        chosen: list[NeighbourMsg] = []
        for sender in sorted(self._heard):
            heard = self._heard[sender]
            if self.memory.hold > 0.0 and heard[-1].t <= lo:
                self._hold(heard[-1])
            while heard and heard[0].t <= lo:  # kept in order of send time
                heard.popleft()
            if not heard:
                del self._heard[sender]
                continue
            newest = meant = heard[-1]
            for m in reversed(heard):
                if m.t <= hi:
                    meant = m
                    break
            # variables from the message meant for this sample, position from the
            # newest: carried forward the least, across no later change of velocity
            if not extrapolate:
                chosen.append(meant.seen(position=newest))
            elif self.memory.ttl > PAPER_WINDOW and self.memory.predict:
                chosen.append(newest.predicted(t, meant, self.period, self.v0, self.gain))
            else:
                chosen.append(meant.seen(at=t, position=newest))
            mark = self._near.get(sender)
            if (
                x is not None
                and y is not None
                and self.memory.hold > 0.0
                and (mark is None or mark[0] != newest.t)
            ):
                seen = chosen[-1]
                self._near[sender] = (newest.t, math.hypot(seen.x - x, seen.y - y) <= self.reach)
        return chosen

    def _within_reach(self, sender: int) -> bool:
        mark = self._near.get(sender)
        return mark is None or mark[1]

    def _hold(self, last: Heard) -> None:
        """Hold a sender whose newest message `last` expired, where it said it was, for `hold`."""
        if self._within_reach(last.id):
            until = last.t + (self.memory.ttl + self.memory.hold) * self.period
            self._held[last.id] = (until, last.seen())
        self._near.pop(last.id, None)

    def held(self, t: float) -> list[NeighbourMsg]:
        """The silent neighbours held at the sample at time t (s), by id (call after `at`).

        A neighbour not heard for `HOLD_AFTER` periods (still counted by `at` within
        its ttl, or expired) is held where its last message said it was (a robot that
        died stands there: the world stops it), with that message's variables, until
        `hold` periods past its ttl, or until it is heard again.
        """
        if self.memory.hold <= 0.0:
            return []
        for sender in [s for s, (until, _) in self._held.items() if until <= t]:
            del self._held[sender]
        silent = t - HOLD_AFTER * self.period
        held = {
            s: h[-1].seen()
            for s, h in self._heard.items()
            if h[-1].t <= silent and self._within_reach(s)
        }
        held.update((s, where) for s, (_, where) in self._held.items())
        return [held[s] for s in sorted(held)]

    def quiet(self, t: float) -> list[int]:
        """The ids of the neighbours held at t (s) silent for `WITNESS_SILENCE` periods, by id.

        Call after `held`. A sender held past its messages is quiet too.
        """
        if self.memory.hold <= 0.0:
            return []
        silent = t - WITNESS_SILENCE * self.period
        quiet = {s for s, h in self._heard.items() if h[-1].t <= silent and self._within_reach(s)}
        quiet.update(self._held)
        return sorted(quiet)

    def take(self) -> list[NeighbourMsg]:
        """Every neighbour's latest message, by id, and forget them (lockstep rounds)."""
        heard, self._heard = self._heard, {}
        return [heard[i][-1].seen() for i in sorted(heard)]
