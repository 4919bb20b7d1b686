import numpy as np
import pytest

from zenform.agents.controller import Controller, Variant
from zenform.agents.law import LawParams
from zenform.agents.neighbours import Heard, Memory, NeighbourTable
from zenform.agents.state import AgentState, Broadcast, Relay
from zenform.agents.wire import heard, shared_from_wire, shared_to_wire
from zenform.transport.codec import StateMsg

T = 0.1


def msg(
    sender: int, t: float, x: float = 0.0, vx: float = 0.0, K: int = 3, seq: int | None = None
) -> Heard:
    seq = round(t / T) if seq is None else seq
    return heard(StateMsg(sender, seq, t, x, 0.0, vx, 0.0, shared_to_wire(Broadcast(K, 0.0, 0.0))))


def test_the_message_of_the_previous_period_is_used_not_the_racing_one():
    table = NeighbourTable(T)
    table.put(msg(1, 1.0, K=4))  # sent at the last sample: meant for this one
    table.put(msg(1, 1.1 - 1e-4, K=5))  # sent "now", racing this sample: for the next one
    (seen,) = table.at(1.1)
    assert seen.shared.K == 4
    (seen,) = table.at(1.2)  # at the next sample the newer one counts
    assert seen.shared.K == 5


def test_a_neighbour_not_heard_for_a_period_is_no_neighbour():
    table = NeighbourTable(T)
    table.put(msg(2, 1.0))
    assert [m.id for m in table.at(1.1)] == [2]
    assert table.at(1.25) == []  # sent 1.5 T ago: that period is over, and it is forgotten
    assert table.at(1.11) == []


def test_positions_are_carried_forward_with_the_commanded_velocity():
    table = NeighbourTable(T)
    table.put(msg(3, 2.0, x=1.0, vx=0.5))
    (seen,) = table.at(2.13)
    assert seen.x == pytest.approx(1.0 + 0.5 * 0.13)


def test_neighbours_come_sorted_by_id_and_take_empties_the_table():
    table = NeighbourTable(T)
    for sender in (5, 1, 3):
        table.put(msg(sender, 1.0))
    assert [m.id for m in table.at(1.1)] == [1, 3, 5]
    lockstep = NeighbourTable(T)
    for sender in (4, 2, 4):
        lockstep.put(msg(sender, 1.0, x=float(sender)))
    assert [(m.id, m.x) for m in lockstep.take()] == [(2, 2.0), (4, 4.0)]
    assert lockstep.take() == []


def test_shared_variables_survive_the_wire_form():
    b = Broadcast(7, 0.1, -0.2, 3, 9, 2, True, True, False, 4, Relay(1.0, -2.0, 3), None)
    assert shared_from_wire(shared_to_wire(b)) == b
    m = StateMsg(8, 1, 0.1, 2.0, 3.0, 0.0, 0.0, shared_to_wire(b))
    n = heard(m).seen()
    assert (n.id, n.x, n.y, n.shared) == (8, 2.0, 3.0, b)


def test_the_position_comes_from_the_newest_message_the_variables_from_the_meant_one():
    table = NeighbourTable(T)
    table.put(msg(1, 1.00, x=0.0, vx=1.0, K=4))  # meant for the sample at 1.1 (sent T ago)
    table.put(msg(1, 1.07, x=0.2, vx=0.0, K=5))  # newer: the neighbour stopped at x = 0.2
    (seen,) = table.at(1.1)
    assert seen.shared.K == 4  # its variables of the previous period
    assert seen.x == pytest.approx(0.2)  # where it is: it stopped at 1.07, not at x = 0.1


def test_a_neighbour_heard_only_just_now_stands_in_with_its_newest_message():
    table = NeighbourTable(T)
    table.put(msg(6, 1.08, x=3.0, K=2))  # just came into range
    (seen,) = table.at(1.1)
    assert (seen.id, seen.shared.K, seen.x) == (6, 2, 3.0)


def test_the_robust_memory_keeps_a_neighbour_for_its_ttl_and_carries_it_forward():
    table = NeighbourTable(T, Memory(ttl=5, extrapolate=True, dedup=True))
    table.put(msg(2, 1.0, x=1.0, vx=0.5, K=4))
    (seen,) = table.at(1.3)  # 3 T later: the paper's robot has forgotten it
    assert (seen.id, seen.shared.K) == (2, 4)
    # the command was a correction that lands in one period (v0 = 0: no drift after it)
    assert seen.x == pytest.approx(1.0 + 0.5 * T)
    assert table.at(1.5) == []  # 5 T: expired
    assert NeighbourTable(T).at(1.3) == []


def test_without_extrapolation_a_position_is_taken_as_sent():
    table = NeighbourTable(T, Memory(ttl=5, extrapolate=False))
    table.put(msg(2, 1.0, x=1.0, vx=0.5))
    (seen,) = table.at(1.3)
    assert seen.x == 1.0


def test_dedup_drops_old_and_duplicate_messages_by_sequence_number():
    table = NeighbourTable(T, Memory(ttl=5, dedup=True))
    table.put(msg(1, 1.0, K=4, seq=10))
    table.put(msg(1, 1.0, K=4, seq=10))  # a duplicate
    table.put(msg(1, 0.9, K=9, seq=9))  # overtaken by the newer one: old
    assert table.dropped == 2
    (seen,) = table.at(1.1)
    assert seen.shared.K == 4
    paper = NeighbourTable(T)
    paper.put(msg(1, 1.0, K=4, seq=10))
    paper.put(msg(1, 1.0, K=4, seq=10))
    assert paper.dropped == 0


def test_the_robust_defaults_ride_out_a_run_of_lost_messages():
    table = NeighbourTable(T, Variant("robust").memory)
    table.put(msg(2, 1.0, K=4))
    (seen,) = table.at(2.5)  # 15 periods without a message
    assert seen.shared.K == 4
    assert table.at(3.0) == []  # 20 periods: expired


def test_the_paper_variant_runs_the_law_as_given_the_robust_one_its_options():
    law = LawParams(n=5, s1=1.0, s2=1.0, T=T, v0=0.2, vmax=2.0, settle_tol=0.002)
    options = {"ttl": 3, "gain": 0.5, "keep_count": True}
    assert Variant("paper", **options).law(law) == law
    assert Variant("paper", **options).memory == Memory()
    robust = Variant("robust", **options).law(law)
    assert (robust.gain, robust.keep_count, robust.settle_tol) == (0.5, True, law.settle_tol)


def test_messages_that_overtook_each_other_are_chosen_by_send_time():
    sent = [msg(1, t, x=t, K=k) for t, k in ((0.95, 1), (1.0, 2), (1.04, 3), (1.07, 4))]
    in_order, shuffled = NeighbourTable(T), NeighbourTable(T)
    for m in sent:
        in_order.put(m)
    for i in (2, 0, 3, 1):  # delays reordered them
        shuffled.put(sent[i])
    (a,) = in_order.at(1.1)
    (b,) = shuffled.at(1.1)
    assert a == b
    assert a.shared.K == 3  # the latest sent at least T/2 before the sample (1.04)
    assert a.x == pytest.approx(1.07)  # the position of the newest


def test_the_robust_robot_blends_a_noisy_pose_with_dead_reckoning():
    law = LawParams(n=1, s1=1.0, s2=1.0, T=T, v0=0.2, vmax=2.0)
    rng = np.random.default_rng(0)
    errors = {}
    for name, weight in (("paper", 1.0), ("robust", 0.3)):
        robot = Controller(
            AgentState.initial(0, 1, 0.0, 0.0), law, Variant(name, pose_weight=weight)
        )
        x, used = 0.0, []
        for k in range(400):
            t = k * T
            result = robot.sample(t, x + rng.normal(0.0, 0.01), rng.normal(0.0, 0.01))
            used.append(robot.position[0] - x)
            x += result.vx * T  # the world holds the command for one period
        errors[name] = float(np.std(used[50:]))
    assert errors["paper"] == pytest.approx(0.01, rel=0.2)
    assert errors["robust"] < 0.6 * errors["paper"]


def test_without_noise_dead_reckoning_agrees_with_the_pose():
    law = LawParams(n=1, s1=1.0, s2=1.0, T=T, v0=0.2, vmax=2.0)
    robot = Controller(AgentState.initial(0, 1, 0.5, 0.0), law, Variant("robust", pose_weight=0.3))
    x = y = 0.0
    for k in range(50):
        result = robot.sample(k * T, x, y)
        assert robot.position == pytest.approx((x, y), abs=1e-12)
        x, y = x + result.vx * T, y + result.vy * T
