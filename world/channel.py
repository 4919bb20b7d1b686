"""The channel: which broadcast reaches which robot, when, and how often.

The world asks its `Channel` once per broadcast, for every robot then within r of the
sender, and the channel decides each directed link's fate: lost or delivered after a
delay, perhaps twice. `sim` and the broker of `zenform launch` ask the same channel
the same questions, and every answer is a counter-based draw (agents.draws) named by
(sender, receiver, sequence number, purpose) under the run's key: the same seed gives
the same decisions in any mode, whatever else happens in between.

The faults, each independent of the others (netem's model where netem has one):

- loss: Bernoulli, each delivery lost with probability `loss`;
- burst: Gilbert-Elliott per directed link over the sender's sequence numbers, a good
  and a bad state moving with p (good -> bad) and r (bad -> good), delivered with
  probability k when good and h when bad; the chain starts in its stationary law;
- delay: `delay` plus jitter, uniform on +-`jitter`, normal of deviation `jitter`
  truncated at 0, or pareto (delay - jitter plus a Lomax of shape 3 and mean jitter),
  never below 0; messages overtake one another when their delays say so;
- reorder: with probability `reorder` a message skips the delay and arrives at once,
  ahead of the delayed ones (netem's reorder);
- duplicate: with probability `duplicate` a second copy, with its own delay;
- partitions: during [start, end) no message crosses between a set of robots and the
  rest;
- pose_noise: Gaussian noise of deviation `pose_noise` (m) on each axis of the pose the
  world tells a robot (drawn per robot and tick, not per link).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from scipy import special

from zenform.agents.draws import uniform
from zenform.world.runlog import DELIVERED, DUPLICATE, LOST, deliveries_record

DelayDist = Literal["uniform", "normal", "pareto"]
PARETO_SHAPE = 3.0  # tail index of the pareto jitter: finite mean and variance

# purposes: the last counter of a draw
_LOSS, _BURST_MOVE, _BURST_PASS, _DELAY, _REORDER, _DUPLICATE, _DUPLICATE_DELAY = range(7)
_PURPOSES = 8
_NOISE_X, _NOISE_Y = 0, 1


@dataclass(frozen=True)
class Burst:
    """Gilbert-Elliott loss (netem's `loss gemodel p r 1-h 1-k`).

    Attributes:
        p: probability of moving from good to bad, per message.
        r: probability of moving from bad to good, per message.
        h: probability a message is delivered in the bad state.
        k: probability a message is delivered in the good state.
    """

    p: float
    r: float
    h: float = 0.0
    k: float = 1.0

    @property
    def loss_rate(self) -> float:
        """The long-run fraction of messages lost."""
        bad = self.p / (self.p + self.r)
        return bad * (1.0 - self.h) + (1.0 - bad) * (1.0 - self.k)


@dataclass(frozen=True)
class Partition:
    """No message crosses between `robots` and the rest during [start, end) s."""

    robots: frozenset[int]
    start: float
    end: float


@dataclass(frozen=True)
class Faults:
    """The channel's faults (see the module's docstring); the default is a perfect channel."""

    loss: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    delay_dist: DelayDist = "uniform"
    duplicate: float = 0.0
    reorder: float = 0.0
    pose_noise: float = 0.0
    burst: Burst | None = None
    partitions: tuple[Partition, ...] = field(default=())


@dataclass(frozen=True)
class Fate:
    """What becomes of one broadcast on each link within range.

    Attributes:
        receivers: the receiver of each copy delivered (a duplicated one appears twice).
        delays: each copy's delay, s.
        duplicate: whether each copy is an extra one.
        lost: the receivers that get nothing.
    """

    receivers: np.ndarray
    delays: np.ndarray
    duplicate: np.ndarray
    lost: np.ndarray


@dataclass(frozen=True)
class Fates:
    """What becomes of several broadcasts at once (`FaultChannel.send_many`).

    Each copy and each lost link names its broadcast by its index in the call; they are
    grouped by broadcast, in the call's order, and within one broadcast ordered as
    `FaultChannel.send` orders its `Fate`.

    Attributes:
        broadcast: the broadcast of each copy delivered.
        receivers: the receiver of each copy (a duplicated one appears twice).
        delays: each copy's delay, s.
        duplicate: whether each copy is an extra one.
        lost_broadcast: the broadcast of each link lost.
        lost: the receiver of each link lost.
    """

    broadcast: np.ndarray
    receivers: np.ndarray
    delays: np.ndarray
    duplicate: np.ndarray
    lost_broadcast: np.ndarray
    lost: np.ndarray


class Decisions:
    """The channel's decisions of one period, gathered for the log's `deliveries` record."""

    def __init__(self) -> None:
        self._clear()

    def _clear(self) -> None:
        self.sender: list[int] = []
        self.receiver: list[int] = []
        self.seq: list[int] = []
        self.outcome: list[int] = []
        self.delay: list[float | None] = []

    def add(self, sender: int, seq: int, fate: Fate) -> None:
        """Note the fate of broadcast `seq` of `sender` on every link."""
        lost = fate.lost.tolist()
        copies = len(fate.receivers) + len(lost)
        self.sender += [sender] * copies
        self.receiver += fate.receivers.tolist() + lost
        self.seq += [seq] * copies
        self.outcome += [DUPLICATE if c else DELIVERED for c in fate.duplicate.tolist()]
        self.outcome += [LOST] * len(lost)
        self.delay += fate.delays.tolist() + [None] * len(lost)

    def add_many(self, senders: np.ndarray, seqs: np.ndarray, fates: Fates) -> None:
        """Note the fates of several broadcasts (`send_many`), as `add` of each in turn."""
        copies, lost = len(fates.receivers), len(fates.lost)
        if lost == 0:  # the copies are grouped by broadcast already
            self.sender += senders[fates.broadcast].tolist()
            self.receiver += fates.receivers.tolist()
            self.seq += seqs[fates.broadcast].tolist()
            self.outcome += np.where(fates.duplicate, DUPLICATE, DELIVERED).tolist()
            self.delay += fates.delays.tolist()
            return
        # each broadcast's copies, then its lost links: a stable sort by broadcast
        order = np.argsort(np.concatenate([fates.broadcast, fates.lost_broadcast]), kind="stable")
        which = np.concatenate([fates.broadcast, fates.lost_broadcast])[order]
        self.sender += senders[which].tolist()
        self.receiver += np.concatenate([fates.receivers, fates.lost])[order].tolist()
        self.seq += seqs[which].tolist()
        outcome = np.concatenate(
            [np.where(fates.duplicate, DUPLICATE, DELIVERED), np.full(lost, LOST)]
        )[order]
        self.outcome += outcome.tolist()
        delays = np.concatenate([fates.delays, np.zeros(lost)])[order].tolist()
        where = order.tolist()  # below `copies`: a copy's delay; from it on: lost, None
        self.delay += [d if i < copies else None for d, i in zip(delays, where, strict=True)]

    def record(self, k: int, t: float) -> dict[str, Any]:
        """The `deliveries` record of period k (at t, s), and start the next period."""
        record = deliveries_record(
            k, t, np.asarray(self.sender, dtype=int), np.asarray(self.receiver, dtype=int),
            self.outcome,
        )  # fmt: skip
        record["seq"], record["delay"] = self.seq, self.delay
        self._clear()
        return record


class Channel(Protocol):
    """Decides the fate of one broadcast on every link within range."""

    def send(self, sender: int, receivers: np.ndarray, seq: int, t: float) -> Fate:
        """The fate of broadcast `seq` of `sender`, sent at time t (s), to `receivers`."""
        ...

    def send_many(
        self,
        senders: np.ndarray,
        seqs: np.ndarray,
        times: np.ndarray,
        which: np.ndarray,
        receivers: np.ndarray,
    ) -> Fates:
        """`send` of several broadcasts in turn: link l of broadcast which[l] to receivers[l]."""
        ...

    def pose_noise(self, robot: int, k: int) -> tuple[float, float]:
        """The error (m) on the pose the world tells `robot` before its sample k."""
        ...


class FaultChannel:
    """The channel of `faults`, its draws keyed by `key` (world.seeds.draw_key).

    Args:
        faults: what goes wrong.
        n: number of robots.
        key: the run's channel key.
        noise_key: the run's key of the sensing-noise draws.
    """

    def __init__(self, faults: Faults, n: int, key: int = 0, noise_key: int = 1) -> None:
        self.faults = faults
        self.key = key
        self.noise_key = noise_key
        self._everyone = np.arange(n)
        # Gilbert-Elliott: per sender, every link's state and the last seq it was moved to
        self._bad: dict[int, np.ndarray] = {}
        self._moved_to: dict[int, int] = {}

    def send(self, sender: int, receivers: np.ndarray, seq: int, t: float) -> Fate:
        """The fate of broadcast `seq` of `sender`, sent at time t (s), to `receivers`."""
        f = self.faults
        receivers = np.asarray(receivers, dtype=int)
        lost = np.zeros(len(receivers), dtype=bool)
        if f.loss > 0.0:
            lost |= self._draw(sender, receivers, seq, _LOSS) < f.loss
        if f.burst is not None:
            lost |= ~self._burst_passes(sender, receivers, seq)
        for cut in f.partitions:
            if cut.start <= t < cut.end:
                inside = np.isin(receivers, list(cut.robots))
                lost |= inside != (sender in cut.robots)
        kept = receivers[~lost]
        delays = self._delays(sender, kept, seq, _DELAY)
        if f.reorder > 0.0:
            delays[self._draw(sender, kept, seq, _REORDER) < f.reorder] = 0.0
        copies = np.zeros(len(kept), dtype=bool)
        if f.duplicate > 0.0:
            twice = kept[self._draw(sender, kept, seq, _DUPLICATE) < f.duplicate]
            if len(twice):
                kept = np.concatenate([kept, twice])
                delays = np.concatenate(
                    [delays, self._delays(sender, twice, seq, _DUPLICATE_DELAY)]
                )
                copies = np.concatenate([copies, np.ones(len(twice), dtype=bool)])
        return Fate(kept, delays, copies, receivers[lost])

    def send_many(
        self,
        senders: np.ndarray,
        seqs: np.ndarray,
        times: np.ndarray,
        which: np.ndarray,
        receivers: np.ndarray,
    ) -> Fates:
        """`send` of several broadcasts in turn, decided at once over all their links.

        Broadcast b is seq `seqs[b]` of `senders[b]`, sent at `times[b]` (s); link l
        goes from broadcast which[l] (ascending: each broadcast's links together) to
        receivers[l]. Every draw is named as `send` names it, and the Gilbert-Elliott
        chains move broadcast by broadcast in the given order, so the fates are those of
        `send` called for each broadcast in turn.
        """
        f = self.faults
        receivers = np.asarray(receivers, dtype=np.int64)
        if not (f.loss or f.burst or f.partitions or f.jitter or f.reorder or f.duplicate):
            links = len(receivers)  # nothing to draw: every link delivered after `delay`
            delays, once, none = np.full(links, f.delay), np.zeros(links, bool), np.zeros(0, int)
            return Fates(which, receivers, delays, once, none, none)
        sender, seq = senders[which], seqs[which]
        lost = np.zeros(len(receivers), dtype=bool)
        if f.loss > 0.0:
            lost |= self._draw(sender, receivers, seq, _LOSS) < f.loss
        if f.burst is not None:
            start = np.searchsorted(which, np.arange(len(senders) + 1))
            for b, (i, q) in enumerate(zip(senders.tolist(), seqs.tolist(), strict=True)):
                its = slice(start[b], start[b + 1])
                lost[its] |= ~self._burst_passes(i, receivers[its], q)
        for cut in f.partitions:
            sent = times[which]
            active = (cut.start <= sent) & (sent < cut.end)
            robots = list(cut.robots)
            lost |= active & (np.isin(receivers, robots) != np.isin(sender, robots))
        kept = ~lost
        to, of, sender, seq = receivers[kept], which[kept], sender[kept], seq[kept]
        delays = self._delays(sender, to, seq, _DELAY)
        if f.reorder > 0.0:
            delays[self._draw(sender, to, seq, _REORDER) < f.reorder] = 0.0
        copies = np.zeros(len(to), dtype=bool)
        if f.duplicate > 0.0:
            twice = self._draw(sender, to, seq, _DUPLICATE) < f.duplicate
            if twice.any():
                again = self._delays(sender[twice], to[twice], seq[twice], _DUPLICATE_DELAY)
                order = np.argsort(np.concatenate([of, of[twice]]), kind="stable")
                to = np.concatenate([to, to[twice]])[order]
                of = np.concatenate([of, of[twice]])[order]
                delays = np.concatenate([delays, again])[order]
                copies = np.concatenate([copies, np.ones(int(twice.sum()), dtype=bool)])[order]
        return Fates(of, to, delays, copies, which[lost], receivers[lost])

    def pose_noise(self, robot: int, k: int) -> tuple[float, float]:
        """Gaussian sensing error (m) of `robot`'s pose before its sample k."""
        sigma = self.faults.pose_noise
        if sigma <= 0.0:
            return 0.0, 0.0
        u = uniform(self.noise_key, robot, k, np.array([_NOISE_X, _NOISE_Y]))
        z = special.ndtri(np.clip(u, 1e-300, None))
        return float(sigma * z[0]), float(sigma * z[1])

    def _draw(
        self, sender: int | np.ndarray, receivers: np.ndarray, seq: int | np.ndarray, purpose: int
    ) -> np.ndarray:
        # scalars first: they mix as Python ints, and only the receivers as an array (one
        # sender and seq per link, as arrays, give the same numbers: see agents.draws)
        return uniform(self.key, sender, seq * _PURPOSES + purpose, receivers)

    def _delays(
        self, sender: int | np.ndarray, receivers: np.ndarray, seq: int | np.ndarray, purpose: int
    ) -> np.ndarray:
        f = self.faults
        if f.jitter <= 0.0 or len(receivers) == 0:
            return np.full(len(receivers), f.delay)
        u = self._draw(sender, receivers, seq, purpose)
        if f.delay_dist == "uniform":
            d = f.delay + f.jitter * (2.0 * u - 1.0)
        elif f.delay_dist == "normal":
            floor = special.ndtr(-f.delay / f.jitter)  # truncated at 0: draw above it
            d = f.delay + f.jitter * special.ndtri(floor + u * (1.0 - floor))
        else:
            scale = f.jitter * (PARETO_SHAPE - 1.0)  # a Lomax of mean `jitter`
            d = f.delay - f.jitter + scale * ((1.0 - u) ** (-1.0 / PARETO_SHAPE) - 1.0)
        return np.maximum(d, 0.0)

    def _burst_passes(self, sender: int, receivers: np.ndarray, seq: int) -> np.ndarray:
        """Move `sender`'s links' chains to `seq` and draw whether each message passes."""
        b = self.faults.burst
        if b is None:
            return np.ones(len(receivers), dtype=bool)
        bad, moved = self._bad.get(sender), self._moved_to.get(sender, -1)
        if bad is None or seq < moved:  # first, or asked about the past: from the start
            bad, moved = self._draw(sender, self._everyone, 0, _BURST_MOVE) < b.p / (b.p + b.r), 0
        for s in range(moved + 1, seq + 1):  # one move per seq: the state at s is keyed
            u = self._draw(sender, self._everyone, s, _BURST_MOVE)
            bad = np.where(bad, u >= b.r, u < b.p)
        if seq >= self._moved_to.get(sender, -1):
            self._bad[sender], self._moved_to[sender] = bad, seq
        passes = np.where(bad[receivers], b.h, b.k)
        return self._draw(sender, receivers, seq, _BURST_PASS) < passes


class PerfectChannel(FaultChannel):
    """Every message arrives, at once, and every pose is exact."""

    def __init__(self, n: int = 0) -> None:
        super().__init__(Faults(), n)
