"""The async world's relay, without Zenoh: who is in range, and where each copy goes."""

import time

import numpy as np

from zenform.experiments.run.config import config_from_dict
from zenform.experiments.run.launch import broker_settings
from zenform.transport.codec import StateMsg
from zenform.world.broker import Broker
from zenform.world.channel import FaultChannel, Faults

SHARED = (2, 0.3, 1.2, 1, 0, 1, False, False, False, 0, None, None)


def broker(n: int, side: float, channel: FaultChannel | None = None) -> Broker:
    config = config_from_dict(
        {
            "name": "relay",
            "seed": 4,
            "swarm": {"n": n, "K0": [1, 1], "area": [side, side]},
            "params": {"r": 3.0, "T": 0.1, "vmax": 2.0},
            "run": {"mode": "async", "duration": 10.0},
        }
    )
    return Broker(broker_settings(config, "relay", ["tcp/127.0.0.1:7447"], None), channel)


def within(b: Broker, i: int) -> list[int]:
    d = np.hypot(*(b.positions - b.positions[i]).T)
    return [j for j in np.flatnonzero(d <= b.s.r).tolist() if j != i]


def test_broadcasts_long_due_go_straight_to_their_receivers_batches():
    n = 30
    channel = FaultChannel(Faults(delay=0.05, jitter=0.04), n, key=9)
    b = broker(n, 6.0, channel)
    reference = FaultChannel(Faults(delay=0.05, jitter=0.04), n, key=9)
    b._wall0 = 1.0  # simulated time is the wall clock's since 1970, s: far after the sends
    msgs = [StateMsg(i, 3, 0.3, 0.0, 0.0, 0.0, 0.0, SHARED) for i in (4, 9, 4)]
    b._relay(msgs, [b"a", b"b", b"c"])
    expected: dict[int, list[tuple[int, bytes]]] = {}
    for msg, data in zip(msgs, [b"a", b"b", b"c"], strict=True):
        fate = reference.send(msg.id, np.array(within(b, msg.id)), msg.seq, msg.t)
        for j in fate.receivers.tolist():
            expected.setdefault(j, []).append((msg.id, data))
    got = {j: batch for j, batch in enumerate(b._batches) if batch}
    assert got == expected and b._delayed == []  # all long due: straight to the batches
    assert b.tracker.sent == 3 and b.tracker.delivered == sum(map(len, expected.values()))


def test_a_delayed_copy_waits_until_it_is_due_then_goes_in_the_order_due():
    n = 30
    faults = Faults(delay=0.05, jitter=0.04)
    b = broker(n, 6.0, FaultChannel(faults, n, key=9))
    reference = FaultChannel(faults, n, key=9)
    b._wall0 = time.time()  # simulated time now: ~0 s; the broadcasts are of t = 100 s
    msgs = [StateMsg(i, 1000, 100.0, 0.0, 0.0, 0.0, 0.0, SHARED) for i in (2, 7)]
    b._relay(msgs, [b"x", b"y"])
    assert not any(b._batches)  # none due yet
    due = []
    for msg, data in zip(msgs, [b"x", b"y"], strict=True):
        fate = reference.send(msg.id, np.array(within(b, msg.id)), msg.seq, msg.t)
        copies = zip(fate.receivers.tolist(), fate.delays.tolist(), strict=True)
        due += [(msg.t + d, j, (msg.id, data)) for j, d in copies]
    b._release(100.05)
    expected: dict[int, list[tuple[int, bytes]]] = {}
    for when, j, item in sorted(due, key=lambda e: e[0]):
        if when <= 100.05:
            expected.setdefault(j, []).append(item)
    assert {j: batch for j, batch in enumerate(b._batches) if batch} == expected
    assert 0 < sum(map(len, expected.values())) < len(due)  # some due, some still waiting
    assert len(b._delayed) == len(due) - sum(map(len, expected.values()))
