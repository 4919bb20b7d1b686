"""The neighbour table: which of its neighbours' messages a robot uses at a sample.

A broadcast sent at a neighbour's sample k carries its variables for sample k + 1, the
position it was at when it sampled and the velocity it then commanded. At its own sample
at time t a robot uses, from each neighbour, the latest message sent between T/2 and
3T/2 before t: the one meant for this sample. A message sent less than T/2 ago is meant
for the next sample (with aligned clocks the neighbours' broadcasts of this very sample
race with it), and one sent 3T/2 or more ago is of a period that is over: the paper's
robot has no memory, so a neighbour not heard in the last period is no neighbour now.

The position handed to the law is the neighbour's position at t, carried forward from
its newest message with the velocity it then commanded (the world holds that velocity
until the neighbour's next sample): with unsynchronised sampling this is what the
paper's p_j(kT) means at the robot's own sample, and the newest message is the one
carried forward the least and across no later change of velocity. With equal clocks and
no delay it is exactly what `sim` passes. If no message falls in the window (a neighbour
that came into range, or whose last message was late), its newest message stands in.
"""

from __future__ import annotations

import collections

from agents.state import NeighbourMsg
from agents.wire import neighbour
from transport.codec import StateMsg

KEEP = 4  # messages kept per neighbour; more than enough for the 3T/2 window


class NeighbourTable:
    """The messages heard from each neighbour, chosen per sample by send time.

    Args:
        period: the sampling period T, s.
    """

    def __init__(self, period: float) -> None:
        self.period = period
        self._heard: dict[int, collections.deque[StateMsg]] = {}

    def put(self, msg: StateMsg) -> None:
        """Keep `msg` among its sender's latest messages."""
        heard = self._heard.get(msg.id)
        if heard is None:
            heard = self._heard[msg.id] = collections.deque(maxlen=KEEP)
        heard.append(msg)

    def at(self, t: float) -> list[NeighbourMsg]:
        """The neighbours for the sample at time t (s), by id; older messages are forgotten."""
        lo, hi = t - 1.5 * self.period, t - 0.5 * self.period
        chosen: list[NeighbourMsg] = []
        for sender in sorted(self._heard):
            heard = self._heard[sender]
            while heard and heard[0].t <= lo:
                heard.popleft()
            usable = [m for m in heard if m.t <= hi]
            if heard:
                newest = max(heard, key=lambda m: m.t)
                meant = max(usable, key=lambda m: m.t) if usable else newest
                # variables from the message meant for this sample, position from the
                # newest: carried forward the least, across no later change of velocity
                chosen.append(neighbour(meant, at=t, position=newest))
            if not heard:
                del self._heard[sender]
        return chosen

    def take(self) -> list[NeighbourMsg]:
        """Every neighbour's latest message, by id, and forget them (lockstep rounds)."""
        heard, self._heard = self._heard, {}
        return [neighbour(heard[i][-1]) for i in sorted(heard)]
