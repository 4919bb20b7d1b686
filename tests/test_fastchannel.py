"""The compiled channel and neighbour tables against the reference: every answer, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from zenform.agents.draws import uniform
from zenform.agents.fastlaw import NS, pack
from zenform.agents.fasttable import FastTables
from zenform.agents.neighbours import PAPER_MEMORY, Heard, Memory, NeighbourTable
from zenform.agents.state import Broadcast, Relay
from zenform.world.channel import Burst, FaultChannel, Faults, Partition
from zenform.world.fastchannel import FastChannel, uniform3

N = 40
T = 0.1


def test_the_counter_draws_are_agents_draws_bit_for_bit():
    rng = np.random.default_rng(1)
    keys = [0, 1, 2**63 - 1, 2**63 + 12345, 2**64 - 1, *rng.integers(0, 2**63, 20).tolist()]
    for key in keys:
        a, b = rng.integers(0, 10**6, size=2).tolist()
        c = np.arange(50)
        expected = uniform(key, a, b, c).tolist()
        assert [uniform3(np.uint64(key), a, b, int(x)) for x in c] == expected


def _faults(dist: str) -> Faults:
    return Faults(
        loss=0.2,
        delay=0.05,
        jitter=0.08,  # above the delay: the normal's truncation at 0 is exercised
        delay_dist=dist,  # type: ignore[arg-type]
        duplicate=0.2,
        reorder=0.2,
        pose_noise=0.01,
        burst=Burst(0.1, 0.3, 0.2, 0.9),
        partitions=(Partition(frozenset({1, 2, 5}), 1.0, 3.0), Partition(frozenset({7}), 2, 4)),
    )


@pytest.mark.parametrize("dist", ["uniform", "normal", "pareto"])
def test_every_decision_is_the_fault_channels(dist):
    rng = np.random.default_rng(3)
    reference = FaultChannel(_faults(dist), N, key=123456789012345, noise_key=2**63 + 5)
    fast = FastChannel(reference, N)
    decided = {"lost": 0, "dup": 0, "late": 0, "now": 0}
    for ask in range(1200):
        sender = int(rng.integers(N))
        # forward in seq mostly, back to the past now and then (the burst chains restart)
        seq = ask // 3 if ask % 4 else int(rng.integers(0, 60))
        receivers = np.sort(rng.choice(N, size=int(rng.integers(0, 15)), replace=False))
        receivers = receivers[receivers != sender]
        t = float(rng.random() * 5)
        a, b = reference.send(sender, receivers, seq, t), fast.send(sender, receivers, seq, t)
        assert a.receivers.tolist() == b.receivers.tolist()
        assert a.delays.tolist() == b.delays.tolist()
        assert a.duplicate.tolist() == b.duplicate.tolist()
        assert a.lost.tolist() == b.lost.tolist()
        assert reference.pose_noise(sender, seq) == fast.pose_noise(sender, seq)
        decided["lost"] += len(a.lost)
        decided["dup"] += int(a.duplicate.sum())
        decided["late"] += int((a.delays > 0).sum())
        decided["now"] += int((a.delays == 0).sum())
    assert min(decided.values()) > 50  # every kind of fate was met, many times


def _shared(rng: np.random.Generator) -> Broadcast:
    dq, dc = rng.normal(size=2).tolist()
    relay = None if rng.random() < 0.5 else Relay(dq, dc, int(rng.integers(5)))
    return Broadcast(
        K=int(rng.integers(1, 9)),
        psi=float(rng.normal()),
        phi=float(rng.normal()),
        xi=int(rng.integers(1, 4)),
        N=int(rng.integers(0, 9)),
        stage=int(rng.integers(1, 3)),
        calm=bool(rng.integers(2)),
        w1=relay,
    )


MEMORIES = [
    (PAPER_MEMORY, 1.0),
    (Memory(ttl=20.0, extrapolate=True, dedup=True), 0.6),
    (Memory(ttl=20.0, extrapolate=True, dedup=True), 1.0),
    (Memory(ttl=20.0, extrapolate=False, dedup=True), 1.0),
    (Memory(ttl=5.0, extrapolate=True, dedup=False), 0.8),
    (Memory(ttl=1.0, extrapolate=True, dedup=True), 1.0),
]


@pytest.mark.parametrize(("memory", "gain"), MEMORIES)
def test_the_tables_choose_what_the_neighbour_table_chooses(memory, gain):
    rng = np.random.default_rng(5)
    v0 = 0.2
    reference = NeighbourTable(T, memory, v0, gain)
    fast = FastTables(3, memory, pool_size=4096, senders=2)  # small: it has to grow
    seqs: dict[int, int] = {}
    serial, t, chosen, dropped = 0, 0.0, 0, 0
    for step in range(2500):
        t += 0.03
        for _ in range(int(rng.integers(0, 6))):
            sender = int(rng.integers(0, 12))
            seq = max(0, seqs.get(sender, 0) + int(rng.integers(-2, 3)))  # repeats, goes back
            seqs[sender] = seq
            late = float(rng.random() * 0.5) if rng.random() < 0.3 else 0.0  # reordered
            msg = Heard(sender, seq, t - late, *rng.normal(size=4).tolist(), _shared(rng))
            row = np.zeros(NS)
            pack(msg.shared, row)
            fast.pool_message(serial, msg, row)
            reference.put(msg)
            fast.put(1, msg, serial)
            serial += 1
        if rng.random() < 0.3:
            expected = reference.at(t)
            assert fast.at(1, t, T, v0, gain) == expected
            chosen += len(expected)
        if step % 700 == 699:  # a restarted robot: a fresh table
            dropped += reference.dropped
            reference = NeighbourTable(T, memory, v0, gain)
            fast.clear(1)
    assert chosen > 300
    assert fast.at(0, t, T, v0, gain) == [] == fast.at(2, t, T, v0, gain)
    assert fast.dropped == dropped + reference.dropped
    assert (fast.dropped > 100) == memory.dedup
