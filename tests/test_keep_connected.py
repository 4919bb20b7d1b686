"""agent.keep_connected: the robust robot's step limit keeps the r-disk graph connected."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from zenform.agents.controller import Variant, link_room
from zenform.agents.law import (
    LawParams,
    connected_velocity,
    gabriel_links,
    held_share,
    link_share,
    slide_onto,
    step,
)
from zenform.agents.state import AgentState, Broadcast, NeighbourMsg
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
from zenform.experiments.sweep.formation import run_case
from zenform.world.kinematics import integrate
from zenform.world.spatial import neighbourhoods

ROOT = Path(__file__).resolve().parents[1]
BASE_N30 = ROOT / "experiments" / "configs" / "faults" / "base-n30.toml"
R = 3.0


def _msg(i: int, x: float, y: float) -> NeighbourMsg:
    return NeighbourMsg(i, x, y, Broadcast(K=1, psi=0.0, phi=0.0))


def test_a_neighbour_inside_the_links_circle_takes_the_link_out() -> None:
    far, witness = _msg(1, 2.0, 0.0), _msg(2, 1.0, 0.3)
    assert gabriel_links(0.0, 0.0, [far, witness]) == [witness]
    aside = _msg(2, 1.0, 1.2)  # outside the circle on (0,0)-(2,0): both links stay
    assert gabriel_links(0.0, 0.0, [far, aside]) == [far, aside]


def test_a_step_that_would_stretch_a_link_past_r_is_cut_at_the_midpoints_disk() -> None:
    j = _msg(1, 2.8, 0.0)
    share = link_share(0.0, 0.0, -0.5, 0.0, [j], R / 2)
    # the robot may end 1.5 m from the midpoint (1.4, 0): 0.1 m of its 0.5 m step
    assert share == pytest.approx(0.2, abs=1e-12)
    assert link_share(0.0, 0.0, 0.5, 0.0, [j], R / 2) == 1.0  # towards it: free
    outside = _msg(1, 3.4, 0.0)  # a stale neighbour already past r: no farther from the middle
    assert link_share(0.0, 0.0, -0.5, 0.0, [outside], R / 2) == 0.0
    assert link_share(0.0, 0.0, 0.2, 0.0, [outside], R / 2) == 1.0


def _connected_start(rng: np.random.Generator, n: int) -> np.ndarray:
    while True:
        pos = rng.uniform(0.0, 9.0, size=(n, 2))  # base-n30's area
        if neighbourhoods(pos, R).connected():
            return pos


def test_synchronous_steps_keep_every_gabriel_link_within_r() -> None:
    # the lockstep argument of docs/algorithm.md, step by step: sparse random starts,
    # every robot steps on exact positions, the world integrates; with and without the
    # limit from the same positions and variables
    rng = np.random.default_rng(4)
    n, steps = 30, 10
    law = LawParams(n=n, s1=1.0, s2=1.0, T=0.1, v0=0.2, vmax=2.0, keep_connected=True, r=R)
    held = broke_without = 0  # steps where the limit acted; where a kept link broke without it
    for _ in range(12):
        pos = _connected_start(rng, n)
        states = [
            AgentState.initial(i, int(rng.integers(1, n)), float(rng.uniform(0, math.pi)),
                               float(rng.uniform(0, math.pi)))
            for i in range(n)
        ]  # fmt: skip
        for _ in range(steps):
            hood = neighbourhoods(pos, R)
            seen = [[_msg(int(j), *pos[j]) for j in hood.of(i)] for i in range(n)]
            links = {(i, m.id) for i in range(n) for m in gabriel_links(*pos[i], seen[i])}
            assert all((j, i) in links for i, j in links)  # both ends chose alike
            moved = {}
            for keep in (True, False):
                p = law if keep else replace(law, keep_connected=False)
                results = [step(states[i], *pos[i], seen[i], p) for i in range(n)]
                vel = np.array([[res.vx, res.vy] for res in results])
                after = integrate(pos, vel, law.T, law.vmax)
                longest = max(float(np.hypot(*(after[i] - after[j]))) for i, j in links)
                moved[keep] = (vel, after, [res.state for res in results])
                if keep:
                    assert longest <= R
                    assert neighbourhoods(after, R).connected()
                else:
                    broke_without += longest > R
            held += bool(np.any(moved[True][0] != moved[False][0]))
            _, pos, states = moved[True]
    assert held >= 20  # the limit acted in a fifth of the steps at least
    assert broke_without >= 5  # and without it kept links broke


def _disconnected_at(seed: int, sets: list[str]) -> float | None:
    on = "agent.keep_connected=true"  # an option: later sets may turn it off again
    config = load_config(BASE_N30, [f"seed={seed}", "run.duration=6.0", on, *sets])
    return run_sim(config, None)["disconnected_at"]


# The averages' robot without keep_connected breaks these starts' graphs; the push's
# capped line steps (the default) happen not to, so the control is the averages'.
AVERAGES = 'agent.agreement="average"'


def test_starts_the_papers_law_disconnects_stay_connected_in_lockstep() -> None:
    lockstep = ['run.mode="lockstep"']
    for seed in (6, 47):  # base-n30 starts whose graph the paper's law breaks at 0.4 s
        assert _disconnected_at(seed, [*lockstep, 'agent.variant="paper"']) is not None
        without = [*lockstep, AVERAGES, "agent.keep_connected=false"]
        assert _disconnected_at(seed, without) is not None
        assert _disconnected_at(seed, [*lockstep, AVERAGES]) is None
        assert _disconnected_at(seed, lockstep) is None


def test_a_start_that_disconnects_under_loss_stays_connected_in_event_mode() -> None:
    loss = ["faults.loss=0.2"]
    assert _disconnected_at(6, [*loss, AVERAGES, "agent.keep_connected=false"]) is not None
    assert _disconnected_at(6, [*loss, AVERAGES]) is None
    assert _disconnected_at(6, loss) is None
    assert _disconnected_at(6, [*loss, 'run.engine="reference"']) is None


def test_a_start_whose_first_messages_are_lost_stays_connected_with_the_start_hold() -> None:
    # scale-loss-default-n1000, seed 19: two links longer than 2 rho, each heard at one end
    # only (the first messages the other way lost), broke at 0.3 s; with the hold both
    # ends hear each other before either moves
    keys = ['agent.variant="robust"', 'run.mode="async"', "faults.loss=0.2", "swarm.n=1000",
            "seed=19", "run.duration=3.0"]  # fmt: skip
    scale = ROOT / "experiments" / "configs" / "scale.toml"
    unheld = run_sim(load_config(scale, [*keys, "agent.start_hold=0"]), None)
    assert unheld["disconnected_at"] == pytest.approx(0.3)
    held = run_sim(load_config(scale, keys), None)  # the default: 10 samples, 1 s
    assert held["disconnected_at"] is None


def test_the_margin_leaves_room_for_the_lattices_diagonal() -> None:
    # a square's diagonal is a Gabriel link (the other corners lie on its circle)
    law = LawParams(n=9, s1=1.0, s2=1.0, T=0.1, v0=0.2, vmax=2.0, r=1.9)
    margin = Variant("robust", keep_connected=True).law(law).link_margin
    assert margin == pytest.approx((1.9 - math.sqrt(2.0)) / 4)
    assert 1.9 - 2 * margin > math.sqrt(2.0)  # 2 rho: the diagonal fits, with room
    wide = replace(law, r=3.0)  # the margin of one period at vmax is below the room there
    assert Variant("robust", keep_connected=True).law(wide).link_margin == pytest.approx(0.2)
    narrow = replace(law, r=1.2)  # the diagonal is out of range: the sides must fit
    assert link_room(narrow) == pytest.approx(0.05)


@pytest.mark.parametrize("case", [12, 58])
def test_formation_sweep_cases_that_stalled_with_the_rule_form(case: int) -> None:
    # 12 (n = 38, 19 rows): a relay 0.26 m off sent a robot down a row (fixed by the
    # relay ahead); 58 (r = 1.7 s1): rows held each other while the margin left room for
    # the lattice's sides only
    result = run_case(case, overrides=("agent.keep_connected=true",))
    assert result.connected and result.formed, result.cause


def test_a_stale_packmate_inside_the_circle_does_not_take_the_link_out() -> None:
    # n = 200, 20% loss, seed 14 near 424 s, rotated: robot 51 flies away from 165 at
    # the edge of the link's disk; its packmate 156, truly abreast of it (farther from
    # 165), is known 0.15 m behind, inside the circle on 51-165. The old witness test
    # took the link out on it (and 156 its own link to 165 on 51): 51 flew out of range.
    law = LawParams(n=200, s1=1.0, s2=1.0, T=0.1, v0=0.2, vmax=2.0, keep_connected=True,
                    r=R, link_margin=0.2)  # fmt: skip
    state = AgentState.initial(51, 10, math.pi / 2, 0.0)  # drifts at v0 along +y
    far = NeighbourMsg(165, 0.0, -2.59, Broadcast(K=10, psi=math.pi / 2, phi=0.0, xi=2))
    behind = NeighbourMsg(156, 0.1, -0.1, Broadcast(K=10, psi=math.pi / 2, phi=0.0, xi=2))
    nbs = [far, behind]
    assert link_share(0.0, 0.0, 0.0, 0.02, nbs, 1.3) == 1.0  # without the margin: out
    assert gabriel_links(0.0, 0.0, nbs, 0.2) == nbs
    res = step(state, 0.0, 0.0, nbs, law)
    assert 0.0 < res.vy < law.v0  # the step is cut: the link to 165 is kept
    end = np.array([res.vx * law.T, res.vy * law.T])
    assert float(np.hypot(*(end - [0.0, -1.295]))) <= 1.3 + 1e-9
    inside = NeighbourMsg(7, 0.0, -1.0, Broadcast(K=10, psi=math.pi / 2, phi=0.0, xi=2))
    res = step(state, 0.0, 0.0, [far, inside], law)
    assert res.vy == pytest.approx(law.v0)  # a witness well inside still takes it out


@pytest.mark.parametrize("held", [False, True])
def test_a_robot_at_its_links_limit_slides_along_the_disk_instead_of_stopping(held: bool) -> None:
    # n = 1000, 20% loss, seed 1 near 2,300 s: robots of row 7 stood beside a pinned
    # robot with their link at 2 rho, each wanting to go up and away from it; every
    # such step lengthens the link, and scaling the whole step stopped them for good.
    # Here i at (0, 0), its neighbour (heard, or held silent) 2 rho to the right.
    T, rho = 0.1, R / 2
    other = _msg(1, 2 * rho, 0.0)
    heard, silent = ([], [other]) if held else ([other], [])
    vx, vy = -1.0, 1.0  # up and away, 0.1414 m a period
    dx, dy = vx * T, vy * T
    cut = held_share(0.0, 0.0, dx, dy, silent, rho, R) if held else link_share(
        0.0, 0.0, dx, dy, heard, rho
    )  # fmt: skip
    assert cut == 0.0  # the whole step scaled: no motion at all
    ux, uy = connected_velocity(0.0, 0.0, vx, vy, T, heard, silent, rho, 0.0, R)
    assert uy * T > 0.09  # it slides up along the disk (most of the step's 0.1 m up)
    assert math.hypot(ux, uy) <= math.hypot(vx, vy)  # never longer than the command
    end = np.array([ux * T, uy * T])
    assert float(np.hypot(*(end - [rho, 0.0]))) <= rho  # ends in the link's disk
    assert float(np.hypot(*(end - [2 * rho, 0.0]))) <= R  # so the link stays within r
    # the other end, stepping alike from its side (mirrored), keeps the link within r
    wx, wy = connected_velocity(2 * rho, 0.0, -vx, vy, T, [_msg(0, 0.0, 0.0)], [], rho, 0.0, R)
    assert float(np.hypot(*(end - [2 * rho + wx * T, wy * T]))) <= R


def test_a_slid_step_is_still_cut_by_the_other_links() -> None:
    # the slide goes onto the tightest link's disk; a second link with 0.05 m of room
    # across the slide's way still holds: the final step is scaled by every link's share
    T, rho = 0.1, R / 2
    right, below = _msg(1, 2 * rho, 0.0), _msg(2, 0.0, -2.9)  # neither witnesses the other
    nbs = [right, below]
    assert gabriel_links(0.0, 0.0, nbs) == nbs
    slid = slide_onto(0.0, 0.0, -0.1, 0.1, right.x, right.y, rho)
    assert 0.0 < link_share(0.0, 0.0, *slid, nbs, rho) < 0.6  # the slide alone would break it
    ux, uy = connected_velocity(0.0, 0.0, -1.0, 1.0, T, nbs, [], rho, 0.0, R)
    assert uy * T > 0.04  # still up by most of below's 0.05 m of room
    for j in nbs:  # ends in every kept link's disk
        assert math.hypot(ux * T - j.x / 2, uy * T - j.y / 2) <= rho


def test_a_quiet_witness_takes_no_link_to_a_robot_heard_out() -> None:
    # partition-n14 seed 15 at 9.0 s: robot 11 (stage two) flies up at vmax, 2.2 m from
    # robot 6 below; robot 0, cut off since 8.0 s (silent 10 periods, still counted
    # within its ttl at its predicted position), lies inside the circle on 11-6. As a
    # witness it took the link out and 11 flew out of 6's range by 9.4 s.
    law = LawParams(n=14, s1=1.0, s2=1.0, T=0.1, v0=0.2, vmax=2.0, keep_connected=True,
                    r=R, link_margin=0.2)  # fmt: skip
    me = Broadcast(K=6, psi=math.pi / 2, phi=0.0, stage=2, N=9, xi=2)
    below = NeighbourMsg(6, 3.819, 0.269, replace(me, N=10))
    cut_off = NeighbourMsg(0, 3.209, 1.791, Broadcast(K=6, psi=math.pi / 2, phi=0.0))
    x, y = 3.384, 2.453
    assert gabriel_links(x, y, [cut_off, below], 0.2) == [cut_off]  # 0 witnesses 11-6
    assert gabriel_links(x, y, [cut_off, below], 0.2, quiet=[0]) == [cut_off, below]
    assert gabriel_links(x, y, [cut_off, below], 0.2, quiet=[0, 6]) == [cut_off]  # both quiet
    held = [NeighbourMsg(0, 3.308, 1.595, cut_off.shared)]
    up = connected_velocity(x, y, 0.0, 2.0, law.T, [cut_off, below], held, 1.3, 0.2, R)
    kept = connected_velocity(x, y, 0.0, 2.0, law.T, [cut_off, below], held, 1.3, 0.2, R, [0])
    assert up == (0.0, 2.0)  # nothing holds 11 to 6
    assert math.hypot(*kept) < 1.9  # the link to 6 cuts the step
    end = np.array([x + kept[0] * law.T, y + kept[1] * law.T])
    assert float(np.hypot(*(end - [(x + below.x) / 2, (y + below.y) / 2]))) <= 1.3 + 1e-9
