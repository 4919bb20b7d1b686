"""The compiled tables hold silent senders as the reference table does (`Memory.hold`).

Both tables get the same messages and the same samples; at each sample the neighbours
(`at`) and the held senders (`held`: id and position, all the law uses of them) must be
equal, bit for bit. The pool is small, so that a message's row is reused long before a
hold of it ends: a held position read from the pool would be wrong.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from zenform.agents.fastlaw import NS, pack
from zenform.agents.fasttable import FastTables, _within, sparse_zeros, widened
from zenform.agents.neighbours import WITNESS_SILENCE, Heard, Memory, NeighbourTable
from zenform.agents.state import Broadcast

T = 0.1
V0, GAIN, REACH = 0.2, 0.8, 1.5
RECEIVER = 1  # of three: the other two must stay empty


class Both:
    """A reference table and the compiled one, fed alike and compared at every sample."""

    def __init__(self, memory: Memory, pool_size: int = 16) -> None:
        self.memory = memory
        self.reference = NeighbourTable(T, memory, V0, GAIN, REACH)
        self.fast = FastTables(3, memory, pool_size=pool_size, senders=2, reach=REACH)
        self.serial = 0
        self.quiet_seen = 0  # quiet senders over all samples

    def put(self, msg: Heard) -> None:
        row = np.zeros(NS)
        pack(msg.shared, row)
        self.fast.pool_message(self.serial, msg, row)
        self.reference.put(msg)
        self.fast.put(RECEIVER, msg, self.serial)
        self.serial += 1

    def sample(self, t: float, x: float = 0.0, y: float = 0.0) -> list[tuple[int, float, float]]:
        """Both tables' sample at t from (x, y): the held (id, x, y), checked equal.

        The quiet ones among them too (`NeighbourTable.quiet`).
        """
        chosen = self.reference.at(t, x, y)
        assert self.fast.at(RECEIVER, t, T, V0, GAIN, x, y) == chosen
        held = [(m.id, m.x, m.y) for m in self.reference.held(t)]
        assert self.fast.held(RECEIVER, t, T) == held
        quiet = self.reference.quiet(t)
        assert self.fast.quiet(RECEIVER, t, T) == quiet
        assert set(quiet) <= {h[0] for h in held}
        self.quiet_seen += len(quiet)
        return held

    def clear(self) -> None:
        """A restarted robot: a fresh table."""
        self.reference = NeighbourTable(T, self.memory, V0, GAIN, REACH)
        self.fast.clear(RECEIVER)


def _msg(sender: int, seq: int, t: float, x: float, y: float = 0.0) -> Heard:
    return Heard(sender, seq, t, x, y, 0.1, 0.0, Broadcast(K=3, psi=0.0, phi=0.0))


@pytest.mark.parametrize("dedup", [True, False])
def test_a_silent_sender_is_held_then_let_go_by_expiry_or_by_a_message(dedup):
    both = Both(Memory(ttl=5.0, dedup=dedup, hold=10.0))
    both.put(_msg(3, 1, 1.0, 0.5))
    both.put(_msg(7, 1, 1.0, 0.9, 0.2))
    assert both.sample(1.05) == []
    assert both.sample(1.35) == [(3, 0.5, 0.0), (7, 0.9, 0.2)]  # silent 3 periods: held
    for t in range(20):  # others' messages reuse every row of the pool
        both.put(_msg(20 + t % 3, t + 1, 1.4 + 0.005 * t, 9.0))
    both.put(_msg(7, 2, 1.45, 3.0))  # 7 heard again, now beyond reach
    assert both.sample(1.55) == [(3, 0.5, 0.0)]  # 3 expired and held as sent, not from the pool
    if dedup:
        both.put(_msg(3, 1, 1.0, 0.5))  # a duplicate, dropped: 3 stays held
        assert both.sample(1.6) == [(3, 0.5, 0.0)]
    assert both.sample(2.45) == [(3, 0.5, 0.0)]  # 7 expired too, but beyond reach
    assert both.sample(2.55) == []  # ttl + hold = 15 periods past its last message: let go
    both.put(_msg(3, 5, 2.6, 1.2))
    both.sample(2.65)
    assert both.sample(3.0) == [(3, 1.2, 0.0)]
    both.put(_msg(3, 6, 3.05, 1.3))  # heard again while held: let go
    assert both.sample(3.1) == []


def test_a_sender_that_left_reach_is_not_held_and_a_restart_forgets_every_hold():
    both = Both(Memory(ttl=5.0, dedup=True, hold=10.0))
    both.put(_msg(4, 1, 1.0, 0.5))
    both.put(_msg(5, 1, 1.0, 3.0))  # beyond the reach of the receiver at the origin
    both.sample(1.05)
    assert both.sample(1.4) == [(4, 0.5, 0.0)]
    assert both.sample(1.6) == [(4, 0.5, 0.0)]  # both expired: 4 held, 5 not
    both.put(_msg(5, 2, 1.65, 0.4))  # back within reach: marked anew at its next sample
    both.sample(1.7)
    assert both.sample(2.0) == [(4, 0.5, 0.0), (5, 0.4, 0.0)]
    both.clear()
    assert both.sample(2.05) == []
    both.put(_msg(4, 1, 2.0, 0.2))  # its seq again: the new table kept no newest seq
    both.sample(2.1)
    assert both.sample(2.35) == [(4, 0.2, 0.0)]


def test_a_message_never_sampled_is_held_as_within_reach():
    # A receiver paused across a message's whole ttl never marked it (as the reference's
    # _near has no entry): held; so is a message older than its ttl when it arrives, which
    # lets go the hold of a newer one and holds where it said it was.
    both = Both(Memory(ttl=5.0, dedup=False, hold=10.0))
    both.put(_msg(6, 1, 1.0, 5.0))  # far, but never marked
    for t in range(20):
        both.put(_msg(20, t + 1, 1.0 + 0.05 * t, 9.0))
    assert both.sample(2.0) == [(6, 5.0, 0.0)]
    both.put(_msg(6, 2, 1.2, 2.0))  # late: expired before it arrived
    assert both.sample(2.05) == [(6, 2.0, 0.0)]
    assert both.sample(2.65) == [(6, 2.0, 0.0)] and both.sample(2.75) == []  # 1.2 s + 1.5 s


RANDOM_MEMORIES = [(5.0, True, True), (3.0, False, True), (20.0, True, False), (1.0, True, True)]


@pytest.mark.parametrize(("ttl", "dedup", "extrapolate"), RANDOM_MEMORIES)
def test_random_messages_are_held_as_the_reference_holds_them(ttl, dedup, extrapolate):
    rng = np.random.default_rng(int(ttl))
    memory = Memory(ttl=ttl, extrapolate=extrapolate, dedup=dedup, hold=7.0)
    both = Both(memory, pool_size=int(ttl * T * 60) + 16)  # ~ the messages of one ttl
    seqs: dict[int, int] = {}
    muted: set[int] = set()
    t, held, counts = 0.0, 0, {"let go by a message": 0, "run out": 0}
    before: set[int] = set()
    heard_since: set[int] = set()  # since the last sample
    for step in range(3000):
        t += 0.03
        if step % 40 == 0:  # some senders fall silent for a while
            muted = set(rng.choice(12, size=6, replace=False).tolist())
        for _ in range(int(rng.integers(0, 5))):
            sender = int(rng.integers(0, 12))
            if sender in muted and rng.random() < 0.97:
                continue
            seq = max(0, seqs.get(sender, 0) + int(rng.integers(-1, 3)))  # repeats, goes back
            seqs[sender] = seq
            late = float(rng.random() * (ttl + 3) * T) if rng.random() < 0.1 else 0.0
            x, y = rng.normal(scale=1.2, size=2).tolist()
            both.put(Heard(sender, seq, t - late, x, y, *rng.normal(scale=0.3, size=2).tolist(),
                           Broadcast(K=int(rng.integers(1, 9)), psi=float(rng.normal()),
                                     phi=0.0)))  # fmt: skip
            heard_since.add(sender)
        if rng.random() < 0.5:
            now = {h[0] for h in both.sample(t, *rng.normal(scale=0.3, size=2).tolist())}
            held += len(now)
            counts["let go by a message"] += len((before - now) & heard_since)
            counts["run out"] += len((before - now) - heard_since)
            before, heard_since = now, set()
        if step % 1000 == 999:
            both.clear()
            before, heard_since = set(), set()
    assert held > 300
    assert both.quiet_seen > 0
    if ttl > WITNESS_SILENCE:  # else every sender held in its ttl is quiet past it
        assert both.quiet_seen < held  # some held senders quiet, not all
    assert min(counts.values()) > 20
    assert both.fast.at(0, t, T, V0, GAIN) == [] == both.fast.at(2, t, T, V0, GAIN)
    assert both.fast.held(0, t, T) == []


def test_without_hold_nothing_is_held_and_there_are_no_hold_entries():
    both = Both(Memory(ttl=5.0, dedup=True))
    both.put(_msg(3, 1, 1.0, 0.5))
    assert both.sample(1.35) == [] and both.sample(2.0) == []
    assert both.fast.hent is None and not math.isinf(both.fast.reach)  # no hold entries


def test_within_reach_is_decided_as_math_hypot_decides_it_also_at_the_edge():
    rng = np.random.default_rng(3)
    cases = 0
    for reach in (1.5, 2.6, 1e-3, math.inf, 0.0):
        for angle in rng.uniform(0, 2 * math.pi, size=300).tolist():
            edge = reach if math.isfinite(reach) else 1.0
            dx, dy = edge * math.cos(angle), edge * math.sin(angle)
            for ulps in (-3, -1, 0, 1, 3):  # a few ulps off the circle, either way
                x = dx
                for _ in range(abs(ulps)):
                    x = math.nextafter(x, math.inf if ulps > 0 else -math.inf)
                assert _within(x, dy, reach) == (math.hypot(x, dy) <= reach)
                cases += 1
    assert _within(3.0, 4.0, 5.0) and not _within(3.0, 4.0000001, 5.0)
    assert cases == 5 * 300 * 5


def test_a_held_sender_is_quiet_after_the_witness_silence_or_past_its_messages():
    both = Both(Memory(ttl=20.0, dedup=True, hold=10.0))
    both.put(_msg(3, 1, 1.0, 0.5))
    both.put(_msg(7, 1, 1.0, 0.9, 0.2))
    assert both.sample(1.35) == [(3, 0.5, 0.0), (7, 0.9, 0.2)]  # silent 3 periods: held
    assert both.reference.quiet(1.35) == []  # not quiet yet
    both.put(_msg(7, 2, 1.5, 0.9, 0.2))
    t = 1.0 + WITNESS_SILENCE * T + 0.01
    assert both.sample(t) == [(3, 0.5, 0.0), (7, 0.9, 0.2)]
    assert both.reference.quiet(t) == [3]  # 3 silent WITNESS_SILENCE periods, 7 fewer
    both.sample(3.05)  # 3's message expired (ttl 20 periods): held past it, still quiet
    assert both.reference.quiet(3.05) == [3, 7]


def test_widened_rows_keep_the_places_in_use_and_zeros_beyond():
    rows = sparse_zeros((3, 2, 4))
    rows[:] = np.arange(24.0).reshape(3, 2, 4) + 1.0
    counts = np.array([0, 1, 2])
    wide = widened(rows, 5, counts)
    assert wide.shape == (3, 5, 4) and wide.flags.writeable
    for i, used in enumerate(counts):
        np.testing.assert_array_equal(wide[i, :used], rows[i, :used])
        assert not wide[i, used:].any()  # never copied: a place past the count is never read
