import math

import numpy as np
import pytest

from zenform.agents.draws import uniform
from zenform.world.channel import Burst, Decisions, FaultChannel, Faults, Partition, PerfectChannel

N = 20
OTHERS = np.arange(1, N)


def fates(channel: FaultChannel, seqs: range, sender: int = 0) -> list[tuple]:
    out = []
    for seq in seqs:
        f = channel.send(sender, OTHERS, seq, seq * 0.1)
        out.append((f.receivers.tolist(), f.delays.tolist(), f.lost.tolist()))
    return out


def lost_fraction(channel: FaultChannel, messages: int) -> float:
    lost = sum(len(channel.send(0, OTHERS, s, s * 0.1).lost) for s in range(messages))
    return lost / (messages * len(OTHERS))


def test_draws_are_named_not_sequential():
    a = uniform(7, 1, np.arange(5), 3, 0)
    b = uniform(7, 1, np.arange(4, -1, -1), 3, 0)[::-1]  # asked in another order
    assert a.tolist() == b.tolist()
    assert float(uniform(7, 1, 2, 3, 0)) == a[2]
    assert uniform(8, 1, 2, 3, 0) != a[2]  # another run's key: other numbers
    many = uniform(7, 1, np.arange(200_000), 3, 0)
    assert abs(many.mean() - 0.5) < 0.005 and abs(many.std() - math.sqrt(1 / 12)) < 0.005


def test_the_same_key_gives_the_same_decisions_in_any_order():
    faults = Faults(loss=0.2, delay=0.05, jitter=0.03, duplicate=0.1, reorder=0.1,
                    burst=Burst(0.1, 0.3))  # fmt: skip
    forward = fates(FaultChannel(faults, N, key=11), range(300))
    # a second channel asked about a later stretch first, then from the start
    other = FaultChannel(faults, N, key=11)
    assert fates(other, range(150, 300)) == forward[150:]
    assert fates(other, range(150)) == forward[:150]
    again = fates(FaultChannel(faults, N, key=11), range(300))
    assert forward == again
    assert forward != fates(FaultChannel(faults, N, key=12), range(300))


def test_bernoulli_loss_rate():
    p = 0.3
    got = lost_fraction(FaultChannel(Faults(loss=p), N, key=3), 2000)
    sigma = math.sqrt(p * (1 - p) / (2000 * len(OTHERS)))
    assert abs(got - p) < 5 * sigma


def test_gilbert_elliott_loses_in_bursts_at_its_long_run_rate():
    burst = Burst(p=0.05, r=0.25)  # h = 0, k = 1: lost exactly while bad
    channel = FaultChannel(Faults(burst=burst), N, key=5)
    lost = np.array([np.isin(OTHERS, channel.send(0, OTHERS, s, 0.0).lost) for s in range(4000)])
    assert abs(lost.mean() - burst.loss_rate) < 0.02
    runs = []  # lengths of the loss bursts of each link
    for link in lost.T:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], link.astype(int), [0]])))
        runs += (edges[1::2] - edges[::2]).tolist()
    assert abs(np.mean(runs) - 1 / burst.r) < 0.5  # bad lasts 1/r messages on average
    bernoulli = FaultChannel(Faults(loss=burst.loss_rate), N, key=5)
    b = np.array([np.isin(OTHERS, bernoulli.send(0, OTHERS, s, 0.0).lost) for s in range(4000)])
    # consecutive losses on a link are far more likely with bursts than independently
    assert (lost[1:] & lost[:-1]).mean() > 3 * (b[1:] & b[:-1]).mean()


def test_a_burst_chain_moves_once_per_sequence_number_even_across_gaps():
    burst = Burst(p=0.2, r=0.2, h=0.0, k=1.0)
    every = FaultChannel(Faults(burst=burst), N, key=9)
    full = {s: every.send(0, OTHERS, s, 0.0).lost.tolist() for s in range(100)}
    gappy = FaultChannel(Faults(burst=burst), N, key=9)
    for s in range(0, 100, 7):  # the sender was out of range in between
        assert gappy.send(0, OTHERS, s, 0.0).lost.tolist() == full[s]


@pytest.mark.parametrize("dist", ["uniform", "normal", "pareto"])
def test_delays_have_the_configured_mean_and_are_never_negative(dist):
    delay, jitter = 0.1, 0.05
    channel = FaultChannel(Faults(delay=delay, jitter=jitter, delay_dist=dist), N, key=2)
    d = np.concatenate([channel.send(0, OTHERS, s, 0.0).delays for s in range(3000)])
    assert d.min() >= 0.0
    assert abs(d.mean() - delay) < 0.01
    assert d.std() > 0.5 * jitter
    if dist == "uniform":
        assert d.min() >= delay - jitter - 1e-12 and d.max() <= delay + jitter + 1e-12


def test_truncated_normal_delay_stays_positive_when_jitter_exceeds_the_mean():
    channel = FaultChannel(Faults(delay=0.01, jitter=0.05, delay_dist="normal"), N, key=2)
    d = np.concatenate([channel.send(0, OTHERS, s, 0.0).delays for s in range(500)])
    assert d.min() >= 0.0 and d.mean() > 0.01  # truncation moves the mean up


def test_reorder_sends_some_messages_at_once_and_duplicates_add_copies():
    channel = FaultChannel(Faults(delay=0.2, reorder=0.25, duplicate=0.1), N, key=4)
    firsts, copies, total = 0, 0, 0
    for s in range(2000):
        f = channel.send(0, OTHERS, s, 0.0)
        firsts += int(np.count_nonzero(f.delays[~f.duplicate] == 0.0))
        copies += int(np.count_nonzero(f.duplicate))
        total += len(OTHERS)
        assert sorted(set(f.receivers[f.duplicate].tolist())) == sorted(
            f.receivers[f.duplicate].tolist()
        )  # at most one extra copy per link
    assert abs(firsts / total - 0.25) < 0.02
    assert abs(copies / total - 0.1) < 0.02


def test_a_partition_cuts_both_ways_only_while_it_lasts():
    cut = Partition(frozenset({0, 1, 2}), start=5.0, end=8.0)
    channel = FaultChannel(Faults(partitions=(cut,)), N, key=1)
    inside = channel.send(1, np.array([0, 2, 3, 4]), 0, 6.0)
    assert inside.receivers.tolist() == [0, 2] and inside.lost.tolist() == [3, 4]
    outside = channel.send(7, np.array([0, 3]), 0, 6.0)
    assert outside.receivers.tolist() == [3] and outside.lost.tolist() == [0]
    healed = channel.send(1, np.array([0, 3]), 1, 8.0)
    assert healed.receivers.tolist() == [0, 3] and healed.lost.tolist() == []


def test_pose_noise_has_the_configured_deviation_and_repeats():
    channel = FaultChannel(Faults(pose_noise=0.02), N, key=1, noise_key=77)
    xy = np.array([channel.pose_noise(3, k) for k in range(4000)])
    assert abs(xy.std() - 0.02) < 0.002 and abs(xy.mean()) < 0.002
    assert channel.pose_noise(3, 17) == FaultChannel(Faults(pose_noise=0.02), N, 5, 77).pose_noise(
        3, 17
    )
    assert PerfectChannel(N).pose_noise(3, 17) == (0.0, 0.0)


def test_the_perfect_channel_delivers_everything_at_once():
    f = PerfectChannel(N).send(0, OTHERS, 5, 0.5)
    assert f.receivers.tolist() == OTHERS.tolist()
    assert f.delays.tolist() == [0.0] * len(OTHERS) and f.lost.tolist() == []


EVERY_FAULT = (
    Faults(),
    Faults(loss=0.3, delay=0.05, jitter=0.03, duplicate=0.2, reorder=0.2),
    Faults(delay=0.02, jitter=0.05, delay_dist="normal", duplicate=0.3),
    Faults(delay=0.1, jitter=0.04, delay_dist="pareto", loss=0.1),
    Faults(burst=Burst(0.2, 0.3, h=0.1, k=0.9), duplicate=0.1),
    Faults(partitions=(Partition(frozenset({0, 1, 2, 3}), 1.0, 3.0),), loss=0.1),
)


@pytest.mark.parametrize("faults", EVERY_FAULT)
def test_send_many_decides_as_send_does_broadcast_by_broadcast(faults):
    rng = np.random.default_rng(5)
    senders = rng.integers(0, N, 60)
    seqs = np.array([int(np.sum(senders[:b] == s)) for b, s in enumerate(senders)]) + 7
    times = np.linspace(0.0, 4.0, len(senders))
    links = [np.flatnonzero(rng.random(N) < 0.5) for _ in senders]
    links = [to[to != s] for to, s in zip(links, senders.tolist(), strict=True)]
    which = np.repeat(np.arange(len(links)), [len(to) for to in links])
    one, many = FaultChannel(faults, N, key=3), FaultChannel(faults, N, key=3)
    by_one = Decisions()
    expected = []
    for s, q, t, to in zip(senders.tolist(), seqs.tolist(), times.tolist(), links, strict=True):
        fate = one.send(s, to, q, t)
        by_one.add(s, q, fate)
        expected.append(fate)
    got = many.send_many(senders, seqs, times, which, np.concatenate(links))
    for b, fate in enumerate(expected):
        copies, lost = got.broadcast == b, got.lost_broadcast == b
        assert got.receivers[copies].tolist() == fate.receivers.tolist()
        assert got.delays[copies].tolist() == fate.delays.tolist()
        assert got.duplicate[copies].tolist() == fate.duplicate.tolist()
        assert got.lost[lost].tolist() == fate.lost.tolist()
    assert got.broadcast.tolist() == sorted(got.broadcast.tolist())  # grouped, in order
    by_many = Decisions()
    by_many.add_many(senders, seqs, got)
    assert by_many.record(0, 0.0) == by_one.record(0, 0.0)
