"""world.asyncworld: the ground truth under zero-order hold, and who is in range."""

import math

import numpy as np

from zenform.world.asyncworld import InRange, ZeroOrderHold

R, VMAX, T = 3.0, 2.0, 0.1  # m, m/s, s


def within(positions: np.ndarray, i: int) -> list[int]:
    d = np.hypot(*(positions - positions[i]).T)
    return [j for j in np.flatnonzero(d <= R).tolist() if j != i]


def test_in_range_is_every_robot_within_r_while_the_robots_move_at_vmax():
    rng = np.random.default_rng(1)
    motion = ZeroOrderHold(rng.uniform(0.0, 22.0, (200, 2)), VMAX)
    in_range = InRange(R, VMAX, T)
    senders = np.arange(200)
    t = 0.0
    for _ in range(30):  # three periods in steps of T/10, headings changing every step
        angle = rng.uniform(0.0, 2 * np.pi, 200)
        for i in range(200):
            motion.hold(i, t, 5.0 * np.cos(angle[i]), 5.0 * np.sin(angle[i]))  # clipped
        t += T / 10
        motion.advance_to(t)
        which, receivers = in_range.links(motion.positions, senders, t)
        for i in senders.tolist():
            assert receivers[which == i].tolist() == within(motion.positions, i)
        assert which.tolist() == sorted(which.tolist())
    assert float(np.max(np.hypot(*motion.velocities.T))) <= VMAX * (1 + 1e-12)


def test_a_pair_closing_at_vmax_for_a_whole_period_is_found():
    gap = R + 2 * VMAX * T - 1e-9  # just inside the candidates' reach at the start
    motion = ZeroOrderHold(np.array([[0.0, 0.0], [gap, 0.0]]), VMAX)
    in_range = InRange(R, VMAX, T)
    assert in_range.links(motion.positions, np.array([0]), 0.0)[1].tolist() == []
    motion.hold(0, 0.0, VMAX, 0.0)
    motion.hold(1, 0.0, -VMAX, 0.0)
    motion.advance_to(T)  # a period later, the candidates not yet rebuilt: now within r
    assert in_range.links(motion.positions, np.array([0, 1]), T)[1].tolist() == [1, 0]


def test_a_hold_moves_a_robot_from_where_it_was_with_its_clipped_command():
    motion = ZeroOrderHold(np.array([[1.0, 2.0], [0.0, 0.0]]), VMAX)
    motion.hold(0, 0.5, 3.0, 4.0)  # 5 m/s: clipped to vmax along (0.6, 0.8)
    assert motion.position(0, 0.5) == (1.0, 2.0)
    motion.hold(0, 1.5, 0.0, 0.0)  # stands from t = 1.5 s, 2 m further
    x, y = motion.position(0, 10.0)
    assert math.isclose(x, 1.0 + 1.2) and math.isclose(y, 2.0 + 1.6)
    motion.advance_to(10.0)
    assert motion.positions.tolist() == [[x, y], [0.0, 0.0]]
    motion.place(np.array([[5.0, 5.0], [6.0, 6.0]]), 10.0)  # a lockstep step: standing
    motion.advance_to(11.0)
    assert motion.positions.tolist() == [[5.0, 5.0], [6.0, 6.0]]
