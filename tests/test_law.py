import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.agents.law import (
    LawParams,
    clip_speed,
    held_share,
    line_target,
    push_target,
    slot_row,
    slot_target,
    step,
    vacant_site,
)
from zenform.agents.neighbours import Heard, Memory, NeighbourTable
from zenform.agents.state import STAGE_RECTANGLE, AgentState, Broadcast, NeighbourMsg, Relay
from zenform.world.formation import fit_lattice, is_formed
from zenform.world.initial import InitialConditions, draw_initial
from zenform.world.sim import Simulator
from zenform.world.spatial import neighbourhoods


def params(n, s1=1.0, s2=1.0, v0=0.2, vmax=2.0):
    return LawParams(
        n=n, s1=s1, s2=s2, T=0.1, v0=v0, vmax=vmax, settle_tol=0.002 * s1, cross_tol=0.1 * s1
    )


def run(sim, steps, until=None):
    for _ in range(steps):
        sim.advance()
        if until is not None and until(sim):
            return True
    return False


def test_line_target_is_eqs_12_to_14():
    assert line_target(0.0, -1.0, 3.0, 1.0) == 1.0  # (12) midpoint
    assert line_target(0.0, -2.0, None, 1.0) == pytest.approx(-0.5)  # (13)
    assert line_target(0.0, None, 3.0, 1.0) == pytest.approx(1.0)  # (14)
    assert line_target(0.7, None, None, 1.0) == 0.7


@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(0.1, 10))
def test_clip_speed_caps_the_length_and_keeps_the_direction(vx, vy, vmax):
    cx, cy = clip_speed(vx, vy, vmax)
    assert math.hypot(cx, cy) <= vmax * (1 + 1e-12)
    if math.hypot(vx, vy) <= vmax:
        assert (cx, cy) == (vx, vy)
    else:
        assert cx * vy == pytest.approx(cy * vx, abs=1e-9)


def test_step_is_pure_and_deterministic():
    me = AgentState.initial(0, 3, 0.4, 1.0)
    nbrs = [
        NeighbourMsg(1, 1.0, 0.5, Broadcast(K=5, psi=0.1, phi=0.9)),
        NeighbourMsg(2, -1.0, 0.2, Broadcast(K=2, psi=2.0, phi=1.3)),
    ]
    a = step(me, 0.0, 0.0, nbrs, params(3))
    b = step(me, 0.0, 0.0, nbrs, params(3))
    assert a == b
    assert me == AgentState.initial(0, 3, 0.4, 1.0)
    # (4)-(5): floor((3 + 5 + 2) / 3) = 3; (6): mean of psi; (7)-(8): mean of phi.
    assert a.state.shared.K == 3
    assert a.state.shared.psi == pytest.approx((0.4 + 0.1 + 2.0) / 3)
    assert a.state.shared.phi == pytest.approx((1.0 + 0.9 + 1.3) / 3)


def test_velocity_is_eq_16_as_a_vector():
    # One robot, no neighbours: Q = q and M = F, so V = v0 l(psi).
    res = step(AgentState.initial(0, 1, 0.3, 1.2), 5.0, -2.0, [], params(1))
    assert (res.vx, res.vy) == pytest.approx((0.2 * math.cos(0.3), 0.2 * math.sin(0.3)))
    # A right neighbour at distance 3 along the line (phi = pi/2: q = x): (14) says move
    # (3 - 1)/2 = 1 m along +x in one step: v̄ = 10 m/s, clipped to vmax.
    phi = math.pi / 2
    me = AgentState.initial(0, 2, phi, phi)
    nb = [NeighbourMsg(1, 3.0, 0.0, Broadcast(K=2, psi=phi, phi=phi))]
    res = step(me, 0.0, 0.0, nb, params(2, v0=0.0, vmax=100.0))
    assert (res.vx, res.vy) == pytest.approx((10.0, 0.0))


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 12), st.integers(0, 2**32 - 1))
def test_floor_consensus_reaches_one_K_within_the_initial_range(n, seed):
    rng = np.random.default_rng(seed)
    K0 = rng.integers(1, n + 1, size=n)
    # A fixed connected graph: a random spanning tree plus a few chords.
    edges = {(int(rng.integers(0, i)), i) for i in range(1, n)}
    edges |= {tuple(sorted(map(int, rng.choice(n, 2, replace=False)))) for _ in range(n // 2)}
    nbrs = {
        i: sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i})
        for i in range(n)
    }
    states = [AgentState.initial(i, int(k), 0.0, 0.0) for i, k in enumerate(K0)]
    p = params(n)
    for _ in range(20 * n * n):
        msgs = [NeighbourMsg(i, float(i), 0.0, s.shared) for i, s in enumerate(states)]
        states = [
            step(s, float(i), 0.0, [msgs[j] for j in nbrs[i]], p).state
            for i, s in enumerate(states)
        ]
        if len({s.shared.K for s in states}) == 1:
            break
    Ks = {s.shared.K for s in states}
    assert len(Ks) == 1
    assert K0.min() <= Ks.pop() <= K0.max()


def test_psi_and_phi_reach_agreement():
    ic = draw_initial(12, 3.0, 5, K_range=(12, 12), area=(5.0, 5.0))
    sim = Simulator(params(12), 3.0, ic)
    run(sim, 300)
    psi = [s.shared.psi for s in sim.states]
    phi = [s.shared.phi for s in sim.states]
    assert max(psi) - min(psi) < 1e-6
    assert max(phi) - min(phi) < 1e-6
    assert min(ic.headings) <= psi[0] <= max(ic.headings)


def on_a_line(n, seed, spacing_range=(0.3, 2.5), angle=0.7):
    """n robots on a line of direction l(angle - pi/2), every phi_i(0) = angle."""
    rng = np.random.default_rng(seed)
    u = np.array([math.sin(angle), -math.cos(angle)])
    q = np.cumsum(rng.uniform(*spacing_range, size=n))
    positions = q[:, None] * u + np.array([2.0, -1.0])
    order = rng.permutation(n)  # ids in no particular order along the line
    return (
        InitialConditions(positions[order], np.full(n, 0.5), np.full(n, angle), np.full(n, n)),
        q[order],
        u,
    )


def test_stage_one_keeps_order_and_reaches_spacing_s1_on_one_line():
    n, s1 = 9, 1.3
    ic, q0, u = on_a_line(n, 1)
    sim = Simulator(params(n, s1=s1, s2=s1), 3.0, ic)
    run(sim, 1500)
    q = sim.positions @ u
    assert list(np.argsort(q)) == list(np.argsort(q0))  # nobody overtook anybody
    gaps = np.diff(np.sort(q))
    assert np.max(np.abs(gaps - s1)) < 1e-3
    normal = np.array([u[1], -u[0]]) @ sim.positions.T
    assert np.ptp(normal) < 1e-6  # still one line


def test_counting_gives_ids_1_to_n_left_to_right():
    n = 11
    ic, _, _ = on_a_line(n, 2)
    ic = InitialConditions(ic.positions, ic.headings, ic.phi, np.full(n, 4))
    sim = Simulator(params(n), 3.0, ic)
    started = run(
        sim, 3000, until=lambda s: any(a.shared.stage == STAGE_RECTANGLE for a in s.states)
    )
    assert started
    # Let the start of stage two spread to everyone before reading the IDs.
    run(sim, n + 2)
    N = np.array([s.shared.N for s in sim.states])
    assert sorted(N) == list(range(1, n + 1))
    assert all(s.shared.stage == STAGE_RECTANGLE for s in sim.states)


def test_counting_from_random_starts_matches_the_order_on_the_line():
    for seed in range(3):
        ic = draw_initial(10, 3.0, seed, K_range=(10, 10), area=(5.0, 5.0))
        sim = Simulator(params(10), 3.0, ic)
        ids = None

        def started(s):
            return any(a.shared.stage == STAGE_RECTANGLE for a in s.states)

        assert run(sim, 3000, until=started)
        phi = sim.states[0].shared.phi
        q = sim.positions @ np.array([math.sin(phi), -math.cos(phi)])
        ids = [s.shared.N for s in sim.states]
        assert sorted(ids) == list(range(1, 11))
        assert list(np.argsort(q)) == list(np.argsort(ids))


SHAPES = [
    # (n, K̄, s1, s2, expected rows)
    (1, 1, 1.0, 1.0, [1]),
    (2, 1, 1.0, 1.5, [1, 1]),  # with s1 = s2 a pair is both a line and a column
    (2, 2, 1.0, 1.0, [2]),
    (10, 1, 1.0, 1.3, [1] * 10),  # a column
    (7, 7, 1.0, 1.0, [7]),  # a line, no stage two
    (12, 4, 1.0, 1.0, [4, 4, 4]),  # n a multiple of K̄
    (23, 5, 1.0, 1.5, [5, 5, 5, 5, 3]),  # 4+ rows, s1 != s2
    (20, 6, 0.8, 1.2, [6, 6, 6, 2]),
]


@pytest.mark.parametrize("fold", ["paper", "direct"])
@pytest.mark.parametrize(("n", "K", "s1", "s2", "rows"), SHAPES)
def test_edge_shapes_form(n, K, s1, s2, rows, fold):
    r = 3.0 * max(s1, s2)
    side = max(1.0, 1.5 * math.sqrt(n) * max(s1, s2))
    ic = draw_initial(n, r, 3, K_range=(K, K), area=(side, side))
    p = replace(params(n, s1=s1, s2=s2, vmax=2.0 * max(s1, s2)), fold=fold)
    sim = Simulator(p, r, ic)

    def formed(s):
        if s.k % 10:
            return False
        fit = fit_lattice(s.positions, s1, s2, K)
        return is_formed(fit, s1, s2, K) and fit.error < 0.01 * min(s1, s2)

    assert run(sim, 8000, until=formed)
    fit = fit_lattice(sim.positions, s1, s2, K)
    assert list(fit.rows) == rows
    assert {s.shared.K for s in sim.states} == {K}
    assert [sum(1 for s in sim.states if s.shared.xi == i + 1) for i in range(len(rows))] == rows
    assert neighbourhoods(sim.positions, r).connected()


def test_of_two_anchors_that_arrived_together_the_higher_id_keeps_the_row():
    # Two robots dropped into row 3 in the same step: equal arrival stamps, same spot.
    b = Broadcast(K=1, psi=0.0, phi=0.0, xi=3, N=5, stage=STAGE_RECTANGLE, anchor=True, arrival=2)
    other = [NeighbourMsg(7, 0.0, 0.0, b)]
    low = step(AgentState(3, b), 0.0, 0.0, other, params(9))
    high = step(AgentState(9, b), 0.0, 0.0, other, params(9))
    assert not low.state.shared.anchor
    assert high.state.shared.anchor


def lower_row(xi, anchor=False, descending=False, arrival=0):
    return Broadcast(
        K=2,
        psi=0.0,
        phi=0.0,
        xi=xi,
        N=5,
        stage=STAGE_RECTANGLE,
        anchor=anchor,
        descending=descending,
        arrival=arrival,
    )


def test_a_row_mate_still_descending_does_not_pull_the_row_up():
    # phi = 0: the line offset c is x, the along-row coordinate q is -y.
    p = params(9, v0=0.0, vmax=100.0)
    me = AgentState(1, lower_row(3))
    landed = [NeighbourMsg(2, 1.0, 0.0, lower_row(3))]
    falling = [NeighbourMsg(2, 1.0, 0.0, lower_row(3, descending=True))]
    assert step(me, 0.0, 0.0, landed, p).vx == pytest.approx(5.0)  # (M - F)/T, M = 0.5
    assert step(me, 0.0, 0.0, falling, p).vx == pytest.approx(0.0)


def test_an_anchor_that_does_not_know_its_side_line_holds_its_place_along_the_row():
    p = params(9, v0=0.0, vmax=100.0)
    me = AgentState(1, lower_row(3, anchor=True, arrival=1))
    ahead = [NeighbourMsg(2, 0.0, -0.4, lower_row(3))]  # downstream of it, 0.4 m along the row
    res = step(me, 0.0, 0.0, ahead, p)
    assert res.vy == pytest.approx(0.0)  # no chase without a known side line
    assert res.state.shared.anchor


@pytest.mark.parametrize("v0", [0.0, 0.2])
def test_a_relay_ahead_stays_true_while_the_relayer_moves(v0):
    # phi = 0: q = -y, c = x. z_1 stands at the origin, the relayer 2 m along the line
    # and 0.3 m off it: its step (0.5 m along, 0.15 m across, plus the drift) moves it.
    p = params(9, v0=v0, vmax=100.0)
    z1 = Broadcast(K=2, psi=0.0, phi=0.0, N=1, w1=Relay(0.0, 0.0, 0))
    me = AgentState(1, Broadcast(K=2, psi=0.0, phi=0.0))
    seen = {}
    for ahead in (False, True):
        res = step(me, 0.3, -2.0, [NeighbourMsg(0, 0.0, 0.0, z1)], replace(p, relay_ahead=ahead))
        x, y = 0.3 + res.vx * p.T, -2.0 + res.vy * p.T  # where its step takes it
        w1 = res.state.shared.w1
        seen[ahead] = (x + w1.dc, -y + w1.dq)  # where a neighbour will take z_1 to be: (c, q)
    drifted = (v0 * p.T, 0.0)  # z_1 drifts with the formation, v0 along psi = 0 (+x)
    assert seen[True] == pytest.approx(drifted, abs=1e-12)
    assert seen[False][0] == pytest.approx(drifted[0] - 0.15, abs=1e-12)  # off by its step
    assert seen[False][1] == pytest.approx(drifted[1] - 0.5, abs=1e-12)
    source = step(AgentState(0, z1), 0.0, 0.0, [], replace(p, relay_ahead=True))
    assert source.state.shared.w1 == Relay(0.0, 0.0, 0)  # the source's own offset stays 0


def test_the_direct_folds_slot_is_the_lattice_site_of_eq_2():
    p = params(23, s1=0.8, s2=1.5)
    z1 = (2.0, -1.0)  # z_1 at (q, c) in the robot's frame: h_11
    assert slot_target(1, 5, 9.0, 9.0, z1, p) == (2.0, -1.0)
    assert slot_target(5, 5, 9.0, 9.0, z1, p) == pytest.approx((2.0 + 4 * 0.8, -1.0))
    assert slot_target(7, 5, 9.0, 9.0, z1, p) == pytest.approx((2.0 + 0.8, -1.0 + 1.5))
    assert slot_target(23, 5, 9.0, 9.0, z1, p) == pytest.approx((2.0 + 2 * 0.8, -1.0 + 6.0))
    assert slot_target(7, 5, 9.0, 4.0, None, p) == (9.0, 4.0)  # z_1 unknown: hold
    assert [slot_row(N, 5) for N in (1, 5, 6, 10, 11, 23)] == [1, 1, 2, 2, 3, 5]


def test_with_the_direct_fold_stage_two_gives_every_robot_its_own_row_at_once():
    # phi = 0: q = -y. z_n (N = 9 = n, no beta) counts itself once settled after its alpha.
    p = replace(params(9), settle_steps=1, fold="direct")
    alpha = Broadcast(K=2, psi=0.0, phi=0.0, N=8, calm=True)
    me = AgentState(4, Broadcast(K=2, psi=0.0, phi=0.0, calm=True))
    res = step(me, 0.0, -5.0, [NeighbourMsg(3, 0.0, -4.0, alpha)], p)
    b = res.state.shared
    assert (b.N, b.stage, b.xi, b.anchor, b.arrival) == (9, STAGE_RECTANGLE, 5, False, 0)
    paper = step(me, 0.0, -5.0, [NeighbourMsg(3, 0.0, -4.0, alpha)], replace(p, fold="paper"))
    assert (paper.state.shared.xi, paper.state.shared.anchor) == (2, True)  # (17)'s z_n
    # a robot that joins: N = 4 of rows of 2 is row 2
    rect = Broadcast(K=2, psi=0.0, phi=0.0, N=5, stage=STAGE_RECTANGLE, xi=3)
    joiner = AgentState(2, Broadcast(K=2, psi=0.0, phi=0.0, N=4))
    assert step(joiner, 0.0, 0.0, [NeighbourMsg(5, 0.0, -1.0, rect)], p).state.shared.xi == 2


def test_a_robot_of_the_direct_fold_heads_straight_for_its_slot():
    # phi = 0: q = -y, c = x. z_1 stands at the origin (a neighbour, 0 hops); robot N = 8
    # of rows of 3 belongs in row 3, column 2: (q, c) = (s1, 2 s2) = (1, 2), i.e. (2, -1).
    p = replace(params(9, v0=0.0, vmax=2.0), fold="direct")
    z1 = Broadcast(K=3, psi=0.0, phi=0.0, N=1, stage=STAGE_RECTANGLE, w1=Relay(0.0, 0.0, 0))
    b = Broadcast(K=3, psi=0.0, phi=0.0, N=8, stage=STAGE_RECTANGLE, xi=3)
    res = step(AgentState(6, b), 0.0, -6.0, [NeighbourMsg(0, 0.0, 0.0, z1)], p)
    assert math.hypot(res.vx, res.vy) == pytest.approx(2.0)  # at vmax
    assert res.vx * (-1.0 + 6.0) == pytest.approx(res.vy * (2.0 - 0.0))  # along the way there
    near = step(AgentState(6, b), 1.95, -1.02, [NeighbourMsg(0, 0.0, 0.0, z1)], p)
    assert (near.vx * p.T, near.vy * p.T) == pytest.approx((0.05, 0.02))  # deadbeat: lands
    alone = step(AgentState(6, b), 0.0, -6.0, [], p)
    assert (alone.vx, alone.vy) == (0.0, 0.0)  # z_1 not known: holds (v0 = 0)


def line_robot(x, y=0.0, phi=math.pi / 2, **shared):
    """A stage-one robot's broadcast at phi = pi/2, where q = x and c = y (to rounding)."""
    return Broadcast(K=3, psi=0.0, phi=phi, **shared)


def push_step(x, y, others, p=None):
    """The push agreement's step of a robot at (x, y) among same-row neighbours (x, y)."""
    p = p or replace(params(50, v0=0.0, vmax=100.0), agreement="push")
    nbrs = [NeighbourMsg(j + 1, ox, oy, line_robot(ox)) for j, (ox, oy) in enumerate(others)]
    return step(AgentState(0, line_robot(x)), x, y, nbrs, p)


def test_push_target_is_s1_past_alpha_or_s1_before_beta_whichever_is_farther():
    assert push_target(0.0, -0.4, 0.5, 1.0) == pytest.approx(0.6)  # compressed: past alpha
    assert push_target(0.0, -2.0, 2.5, 1.0) == pytest.approx(1.5)  # stretched: before beta
    assert push_target(0.0, -2.0, 0.5, 1.0) == pytest.approx(-0.5)  # the larger of -1, -0.5
    assert push_target(0.0, -1.0, 1.0, 1.0) == 0.0  # spaced s1: at rest
    assert push_target(0.0, -0.4, None, 1.0) == pytest.approx(0.6)  # a right end pushed
    assert push_target(0.0, -2.0, None, 1.0) == pytest.approx(-0.5)  # else (13)
    assert push_target(0.0, None, 2.0, 1.0) == pytest.approx(0.5)  # a left end: (14)
    assert push_target(0.7, None, None, 1.0) == 0.7


def test_push_corrects_at_most_half_the_nearest_gap_a_step_but_a_quarter_of_vmax_always():
    p = replace(params(50, v0=0.0, vmax=10.0), agreement="push")  # 1 m a step at most
    # 0.9 m behind alpha, beta 3 m ahead: towards q_beta - s1 = 2, 0.45 m (half 0.9) a step
    result = push_step(0.0, 0.0, [(-0.9, 0.0), (3.0, 0.0)], p)
    assert result.vx * 0.1 == pytest.approx(0.45)
    assert result.vy == pytest.approx(0.0, abs=1e-12)
    # 0.1 m behind alpha: half the gap would be 0.05 m; a quarter of vmax T is 0.25 m
    assert push_step(0.0, 0.0, [(-0.1, 0.0), (3.0, 0.0)], p).vx * 0.1 == pytest.approx(0.25)
    # a short correction is not touched: 0.9 m from both, to q_alpha + s1 = 0.1
    assert push_step(0.0, 0.0, [(-0.9, 0.0), (0.9, 0.0)], p).vx * 0.1 == pytest.approx(0.1)


def test_push_leaves_a_line_spaced_s1_at_rest():
    result = push_step(0.0, 0.0, [(-1.0, 0.0), (1.0, 0.0), (2.0, 0.0)])
    assert (result.vx, result.vy) == pytest.approx((0.0, 0.0), abs=1e-12)


def test_push_waits_until_the_robot_is_on_its_line_across():
    # the row's offsets average 0.1 m from the robot's: (9) first, and along the
    # line the paper's midpoint, not the push
    result = push_step(0.0, 0.0, [(-0.4, 0.3), (0.5, 0.0)])
    paper = push_step(0.0, 0.0, [(-0.4, 0.3), (0.5, 0.0)], replace(params(50, v0=0.0,
                      vmax=100.0), agreement="average"))  # fmt: skip
    assert (result.vx, result.vy) == (paper.vx, paper.vy)
    assert result.vx * 0.1 == pytest.approx(0.05)  # (12), under the cap of 0.25 m


def test_push_agrees_phi_by_the_minimum_over_the_row():
    p = replace(params(50), agreement="push")
    nbrs = [NeighbourMsg(1, 1.0, 0.0, line_robot(1.0, phi=1.2)),
            NeighbourMsg(2, 2.0, 0.0, line_robot(2.0, phi=1.4))]  # fmt: skip
    assert step(AgentState(0, line_robot(0.0, phi=1.3)), 0.0, 0.0, nbrs, p).state.shared.phi == 1.2


@pytest.mark.parametrize("agreement", ["push", "average"])
def test_a_compressed_line_spaces_out_in_order_n_steps_with_the_push(agreement):
    # 40 robots 0.3 m apart on one line, ids in random order; n = 1000 so that nobody
    # starts stage two. The push spaces them at s1 within 6n steps (measured: 86 steps
    # at n = 20, 175 at n = 40: the compression travels a hop a step); the paper's
    # midpoints, a diffusion, do not (still 4.5e-5 m off after 800 steps at n = 20).
    n, steps = 40, 240
    ic, q0, u = on_a_line(n, 3, spacing_range=(0.3, 0.3))
    p = replace(params(1000, v0=0.0), agreement=agreement)
    sim = Simulator(p, 3.0, ic)
    run(sim, steps)
    q = sim.positions @ u
    gaps = np.diff(np.sort(q))
    if agreement == "push":
        assert list(np.argsort(q)) == list(np.argsort(q0))  # nobody overtook anybody
        assert np.max(np.abs(gaps - 1.0)) < 1e-6
    else:
        assert np.max(np.abs(gaps - 1.0)) > 0.1


def _rect(K=6, psi=0.0, phi=math.pi / 2, N=2, xi=1, w1=None):
    return Broadcast(K=K, psi=psi, phi=phi, xi=xi, N=N, stage=STAGE_RECTANGLE, w1=w1)


def test_a_held_neighbour_keeps_the_robot_within_two_radii_of_where_it_was():
    dead = NeighbourMsg(9, 0.0, 0.0, _rect())
    # the robot at 2 m, stepping 1 m straight away: the link's disk of radius 1.2 m
    # around the midpoint (1, 0) lets it go to 2.2 m only
    share = held_share(2.0, 0.0, 1.0, 0.0, [dead], 1.2, 3.0)
    assert share == pytest.approx(0.2)
    assert held_share(2.0, 0.0, -1.0, 0.0, [dead], 1.2, 3.0) == 1.0  # towards it: free
    # another held robot inside the circle on the link witnesses it: the link is not held
    witness = NeighbourMsg(4, 1.0, 0.1, _rect())
    assert held_share(2.0, 0.0, 1.0, 0.0, [dead, witness], 1.2, 3.0) == pytest.approx(
        held_share(2.0, 0.0, 1.0, 0.0, [witness], 1.2, 3.0)
    )
    # a held robot beyond r is not held (a link lost anyway)
    assert held_share(3.5, 0.0, 1.0, 0.0, [dead], 1.2, 3.0) == 1.0


def test_step_cuts_a_step_short_for_a_held_neighbour_only_with_keep_connected():
    p = replace(params(14), keep_connected=True, r=3.0, link_margin=0.2, fold="direct")
    me = AgentState(0, _rect(N=9, xi=2, w1=Relay(-20.0, 0.0, 1)))
    heard = [NeighbourMsg(1, 2.0, 1.0, _rect(N=8, xi=2, w1=Relay(-20.0, 0.0, 1)))]
    dead = [NeighbourMsg(9, 2.5, 0.0, _rect())]
    free = step(me, 0.0, 0.0, heard, p)
    held = step(me, 0.0, 0.0, heard, p, dead)
    assert math.hypot(free.vx, free.vy) == pytest.approx(2.0)  # flying to its far site
    assert math.hypot(held.vx, held.vy) < math.hypot(free.vx, free.vy)
    loose = replace(p, keep_connected=False)
    unheld, plain = step(me, 0.0, 0.0, heard, loose, dead), step(me, 0.0, 0.0, heard, loose)
    assert (unheld.vx, unheld.vy) == (plain.vx, plain.vy)


def test_the_table_holds_a_silent_sender_at_its_last_position_for_hold_periods():
    table = NeighbourTable(0.1, Memory(ttl=20.0, dedup=True, hold=30.0), v0=0.2)
    b = _rect()
    table.put(Heard(3, 10, 1.0, 2.0, 1.0, 0.5, 0.0, b))
    assert [m.id for m in table.at(1.25)] == [3] and table.held(1.25) == []
    # silent for 3 periods: still a neighbour (ttl 2 s), and held where it said it was
    assert [m.id for m in table.at(1.35)] == [3]
    assert table.held(1.35) == [NeighbourMsg(3, 2.0, 1.0, b)]
    assert table.at(3.05) == []  # its message expired ...
    assert table.held(3.05) == [NeighbourMsg(3, 2.0, 1.0, b)]  # ... and it is held still
    assert table.held(5.95) != [] and table.held(6.05) == []  # for 3 s more
    table.at(3.1)
    table.put(Heard(3, 11, 3.5, 4.0, 1.0, 0.0, 0.0, b))  # heard again: let go
    assert table.held(3.6) == [] and [m.id for m in table.at(3.6)] == [3]
    unheld = NeighbourTable(0.1, Memory(ttl=20.0, dedup=True), v0=0.2)
    unheld.put(Heard(3, 10, 1.0, 2.0, 1.0, 0.5, 0.0, b))
    assert unheld.at(1.35) != [] and unheld.held(1.35) == []


def test_the_vacant_site_is_the_nearest_whose_id_no_neighbour_holds_and_where_none_stands():
    p = replace(params(14), fold="direct")
    # phi = 0: q = -y, c = x; z_1 at (q, c) = (0, 0): site of N at q = (N - 1) % 6, c = (N - 1) // 6
    nbs = [NeighbourMsg(j, float((j - 1) // 6), -float((j - 1) % 6), _rect(N=j, phi=0.0))
           for j in range(1, 15) if j not in (8, 9)]  # fmt: skip
    from zenform.agents.law import _Frame

    frame = _Frame(math.sin(0.0), math.cos(0.0))
    # the robot stands near site 9 (q 2, c 1): of the vacant 8 and 9, 9 is nearer
    assert vacant_site(0, 6, (0.0, 0.0), 2.2, 1.1, nbs, frame, p) == (9, 2.0, 1.0)
    # a neighbour holding ID 9 elsewhere, and one standing in site 8's cell
    held9 = NeighbourMsg(20, 5.0, -5.0, _rect(N=9, phi=0.0))
    on8 = NeighbourMsg(21, 1.2, -0.8, _rect(N=0, phi=0.0))
    assert vacant_site(0, 6, (0.0, 0.0), 2.2, 1.1, [*nbs, held9], frame, p) == (8, 1.0, 1.0)
    assert vacant_site(0, 6, (0.0, 0.0), 2.2, 1.1, [*nbs, held9, on8], frame, p) is None


def test_a_restarted_robot_takes_the_formations_variables_then_a_vacant_sites_id():
    p = replace(params(14), fold="direct", rejoin=True)
    # phi = pi/2: q = x, c = y; two robots of stage two at sites 2 and 3 of row 1, z_1 at 0
    nbs = [NeighbourMsg(j, float(j - 1), 0.0, _rect(N=j, w1=Relay(-float(j - 1), 0.0, 1)))
           for j in (2, 3)]  # fmt: skip
    fresh = AgentState(5, Broadcast(K=3, psi=1.0, phi=0.3))  # a new process: stage one
    first = step(fresh, 3.2, 0.4, nbs, p)
    b = first.state.shared
    assert (b.K, b.psi, b.phi, b.N, b.stage) == (6, 0.0, math.pi / 2, 0, 1)
    # it holds its place (drifts on its old psi) until its frame is the formation's
    assert (first.vx, first.vy) == pytest.approx((0.2 * math.cos(1.0), 0.2 * math.sin(1.0)))
    second = step(first.state, 3.2, 0.4, nbs, p)
    # sites 1, 4, ... are vacant; site 4 at (3, 0) is the nearest and it is in its cell
    assert (second.state.shared.N, second.state.shared.stage, second.state.shared.xi) == (4, 2, 1)
    # without rejoin it stays in stage one and averages K, psi and phi with them
    plain = step(fresh, 3.2, 0.4, nbs, replace(p, rejoin=False)).state.shared
    assert plain.stage == 1 and plain.K != 6


def test_robots_of_stage_two_leave_a_latecomer_out_of_their_row_with_rejoin():
    p = replace(params(14), fold="direct", rejoin=True)
    me = AgentState(1, _rect(N=2, w1=Relay(-1.0, 0.0, 1)))
    late = NeighbourMsg(5, 1.5, 0.0, Broadcast(K=3, psi=1.0, phi=0.3))
    with_late = step(me, 1.0, 0.0, [late], p).state.shared
    assert (with_late.K, with_late.psi, with_late.phi) == (6, 0.0, math.pi / 2)
    mixed = step(me, 1.0, 0.0, [late], replace(p, rejoin=False)).state.shared
    assert (mixed.K, mixed.psi) != (6, 0.0)


def test_a_line_robot_that_holds_a_silent_neighbour_is_not_the_lines_left_end_with_rejoin():
    # phi = pi/2: q = x. Robot 0 held N = 7 and stands settled at the left end of what it
    # hears: its left neighbour (N = 6) went silent, cut off by a partition. Counting
    # again it would take N = 1, a second z_1; with rejoin it keeps 7 while it holds the
    # silent robot (docs/algorithm.md, "Holding a silent neighbour, and rejoining").
    p = replace(params(14), keep_count=True, fold="direct", rejoin=True)
    line = Broadcast(K=6, psi=0.0, phi=math.pi / 2, N=7, calm=True)
    me = AgentState(0, line, calm_steps=p.settle_steps)
    right = [NeighbourMsg(3, 1.0, 0.0, replace(line, N=8))]
    silent = [NeighbourMsg(5, -1.0, 0.0, replace(line, N=6))]
    assert step(me, 0.0, 0.0, right, p, silent).state.shared.N == 7
    assert step(me, 0.0, 0.0, right, p).state.shared.N == 1  # nobody held: it counts again
    assert step(me, 0.0, 0.0, right, replace(p, rejoin=False), silent).state.shared.N == 1
    # no ID yet: it does not start a count while the silent robot, on its left, may be
    # its alpha (partition-n14 seed 17: cut off mid-count, it became a second z_1); a
    # silent robot on its right does not stop it
    fresh = AgentState(0, replace(line, N=0), calm_steps=p.settle_steps)
    assert step(fresh, 0.0, 0.0, right, p, silent).state.shared.N == 0
    assert step(fresh, 0.0, 0.0, right, replace(p, rejoin=False), silent).state.shared.N == 1
    silent_right = [NeighbourMsg(5, 2.0, 0.0, replace(line, N=9))]
    assert step(fresh, 0.0, 0.0, right, p, silent_right).state.shared.N == 1
    # a left neighbour it hears still counts it on, held robot or not
    left = NeighbourMsg(4, -1.0, 0.0, replace(line, N=4))
    assert step(me, 0.0, 0.0, [left, *right], p, silent).state.shared.N == 5


def test_a_robot_of_stage_two_takes_z1s_relay_from_a_latecomer_with_rejoin():
    # phi = pi/2: q = x, c = y. A robot of stage two (N = 9, row 2) hears z_1 only
    # through a latecomer (stage one, no ID) 1 m to its left: z_1 relayed 5 m beyond it.
    # It leaves the latecomer out of K, psi, phi, but not out of the relay (a latecomer
    # may be the only link to the lattice), and heads for its slot.
    p = replace(params(14), fold="direct", rejoin=True)
    me = AgentState(1, _rect(N=9, xi=2))
    late = NeighbourMsg(5, -1.0, 0.0, Broadcast(K=3, psi=1.0, phi=0.3, w1=Relay(-5.0, 0.0, 2)))
    b = step(me, 0.0, 0.0, [late], p).state.shared
    assert (b.K, b.psi, b.phi) == (6, 0.0, math.pi / 2)
    assert b.w1 is not None and b.w1.hops == 3
    assert b.w1.dq == pytest.approx(-6.0) and b.w1.dc == pytest.approx(0.0)


def test_only_a_robot_that_no_longer_hears_a_held_neighbour_is_asked_where_the_line_put_it():
    # phi = pi/2: q = x, c = y. Robot 0 (N = 5, stage one) stands at q = 4 and hears a
    # robot of stage two (N = 6) that relays z_1 at q = 0.8: the line put N = 5 at 4.8,
    # 0.8 m from where it stands (a relay 30-40 hops long was off by this much at n = 100,
    # 20% loss). It enters stage two with its ID while every robot it holds is still heard
    # (a few messages lost); holding one silent past its ttl (cut off?), it rejoins.
    p = replace(params(14), keep_count=True, fold="direct", rejoin=True)
    line = Broadcast(K=6, psi=0.0, phi=math.pi / 2, N=5, calm=True)
    me = AgentState(0, line)
    left = NeighbourMsg(4, 3.0, 0.0, replace(line, N=4))
    right = NeighbourMsg(3, 5.0, 0.0, _rect(N=6, w1=Relay(-4.2, 0.0, 3)))
    joined = step(me, 4.0, 0.0, [left, right], p, [left]).state.shared
    assert (joined.N, joined.stage) == (5, STAGE_RECTANGLE)
    gone = NeighbourMsg(9, 2.0, 0.0, replace(line, N=3))
    rejoins = step(me, 4.0, 0.0, [left, right], p, [left, gone]).state.shared
    assert (rejoins.N, rejoins.stage) == (0, 1)
    # standing where the line put it, it enters stage two either way
    placed = step(me, 4.6, 0.0, [left, right], p, [left, gone]).state.shared
    assert (placed.N, placed.stage) == (5, STAGE_RECTANGLE)


def test_a_latecomer_that_hears_no_relay_of_z1_seeks_site_1_where_the_lattice_puts_it():
    # phi = pi/2: q = x, c = y. z_1 died with six others; the survivors of stage two still
    # stand at their sites (IDs 4 and 5 of row 1 at q 3 and 4, ID 7 of row 2 at q 0, c 1)
    # but their relay of z_1 has run out. A latecomer that has taken the formation's
    # variables seeks site 1, (0, 0), where the robot of the lowest ID puts it: inside its
    # cell it becomes z_1, the relay's new source. Without that it held its place forever.
    p = replace(params(14), fold="direct", rejoin=True)
    nbs = [NeighbourMsg(12, 3.0, 0.0, _rect(N=4)), NeighbourMsg(13, 4.0, 0.0, _rect(N=5)),
           NeighbourMsg(7, 0.0, 1.0, _rect(N=7, xi=2))]  # fmt: skip
    agreed = Broadcast(K=6, psi=0.0, phi=math.pi / 2)
    inside = step(AgentState(3, agreed), 0.2, 0.1, nbs, p).state.shared
    assert (inside.N, inside.stage, inside.xi, inside.w1) == (1, STAGE_RECTANGLE, 1, None)
    # from site 2's cell (vacant, nearer) it still heads for site 1, straight along -q
    away = step(AgentState(3, agreed), 1.1, 0.0, nbs, p)
    assert away.state.shared.N == 0 and away.vx < -1.0 and away.vy == pytest.approx(0.0)
    # a latecomer of lower id already standing in site 1's cell: it waits for its relay
    first = NeighbourMsg(2, 0.1, 0.0, agreed)
    wait = step(AgentState(3, agreed), 1.1, 0.0, [*nbs, first], p)
    assert wait.state.shared.N == 0 and (wait.vx, wait.vy) == pytest.approx((0.2, 0.0))
    # with z_1's relay heard it takes the nearest vacant site, 2, as before
    relayed = [replace(m, shared=replace(m.shared, w1=Relay(-m.x, -m.y, 1))) for m in nbs]
    assert step(AgentState(3, agreed), 1.1, 0.0, relayed, p).state.shared.N == 2
