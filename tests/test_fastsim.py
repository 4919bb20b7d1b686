"""The fast lockstep engine against the reference: the same law, the same runs, bit for bit."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from zenform.agents import fastlaw
from zenform.agents.law import AGREEMENTS, ANCHORS, FOLDS, GAMMAS, ROW_CHANGES, LawParams, step
from zenform.agents.state import AgentState, Broadcast, NeighbourMsg, Relay
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
from zenform.world.fastsim import (
    CompiledLinks,
    graph_connected,
    integrate,
    lists_work,
    neighbour_lists,
)
from zenform.world.kinematics import integrate as reference_integrate
from zenform.world.spatial import neighbourhoods

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "experiments" / "configs"


def test_py_hypot_is_cpythons_math_hypot_bit_for_bit() -> None:
    # normal numbers only: on subnormal ones (speeds below 1e-307 m/s) CPython 3.11 rounds
    # differently in the last place, which no run can meet
    rng = np.random.default_rng(11)
    values = np.concatenate(
        [rng.normal(size=(20_000, 2)) * scale for scale in (1e-290, 1e-8, 1.0, 2.0, 1e8, 1e300)]
    )
    values = np.concatenate([values, [[3.0, 4.0], [0.0, -0.0], [0.0, 1e-300], [-2.0, 2.0]]])
    differ = [(x, y) for x, y in values.tolist() if fastlaw.py_hypot(x, y) != math.hypot(x, y)]
    assert differ == []


def _points(rng: np.random.Generator, trial: int) -> tuple[np.ndarray, float]:
    n = int(rng.integers(2, 300))
    if trial % 3 == 0:  # a lattice: many pairs exactly r apart, the k-d tree's edge cases
        k = int(rng.integers(1, 20))
        grid = np.array([[i % k, i // k] for i in range(n)], dtype=float)
        return grid * rng.choice([0.5, 1.0, 1.5]) + rng.uniform(-50, 50, size=2), 3.0
    if trial % 3 == 1:  # spread thin: coarser cells
        return rng.uniform(0, 40 * math.sqrt(n), size=(n, 2)), float(rng.uniform(1, 5))
    return rng.uniform(0, math.sqrt(n / 0.4), size=(n, 2)), float(rng.uniform(1, 5))


def test_neighbour_lists_are_the_k_d_trees_pairs() -> None:
    rng = np.random.default_rng(3)
    work = lists_work()  # reused across swarms of every size, as a simulator reuses it
    for trial in range(200):
        pts, r = _points(rng, trial)
        start, senders, work = neighbour_lists(pts, r, np.arange(len(pts)), work)
        ref = neighbourhoods(pts, r)
        assert np.array_equal(start, ref.start), trial
        assert np.array_equal(senders, ref.senders), trial
        assert graph_connected(start, senders) == ref.connected(), trial


def test_lists_of_robots_in_slots_are_the_k_d_trees_by_id() -> None:
    rng = np.random.default_rng(4)
    work = lists_work()
    for trial in range(100):
        pts, r = _points(rng, trial)
        ids = rng.permutation(len(pts))  # the robot in each slot, as FastSimulator keeps them
        slot = np.argsort(ids)
        start, senders, work = neighbour_lists(pts[ids], r, slot, work)
        links = CompiledLinks(len(pts), start, senders, ids, slot)
        ref = neighbourhoods(pts, r)
        assert np.array_equal(links.by_id.start, ref.start), trial
        assert np.array_equal(links.senders, ref.senders), trial
        assert np.array_equal(links.receivers, ref.receivers), trial
        assert links.links == ref.links and links.connected() == ref.connected(), trial
        for s in range(len(pts)):  # each slot's list in ascending id: the law's sum order
            assert np.all(np.diff(ids[senders[start[s] : start[s + 1]]]) > 0), trial


def test_integrate_is_the_worlds_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    pos = rng.uniform(-10, 10, size=(5000, 2))
    vel = rng.normal(size=(5000, 2)) * 2.0
    vel[::7] *= 0.01
    assert np.array_equal(integrate(pos, vel, 0.1, 2.0), reference_integrate(pos, vel, 0.1, 2.0))


def _relay(rng: np.random.Generator, n: int) -> Relay | None:
    if rng.random() < 0.3:
        return None
    return Relay(float(rng.normal()), float(rng.normal()), int(rng.integers(0, n + 2)))


def _broadcast(rng: np.random.Generator, n: int, like: Broadcast | None) -> Broadcast:
    """A random set of variables; near `like` often, so that every branch is taken."""
    stage = int(rng.integers(1, 3))
    xi = int(rng.integers(1, 5)) if stage == 2 else 1
    if like is not None and rng.random() < 0.6:
        xi = like.xi
    K = int(rng.integers(1, n + 1)) if like is None or rng.random() < 0.3 else like.K
    phi = float(rng.uniform(0, math.pi)) if like is None or rng.random() < 0.3 else like.phi
    return Broadcast(
        K=K,
        psi=float(rng.uniform(0, math.pi)),
        phi=phi + (float(rng.normal()) * 1e-5 if rng.random() < 0.3 else 0.0),
        xi=xi,
        N=int(rng.integers(0, n + 1)) if rng.random() < 0.7 else 0,
        stage=stage,
        calm=bool(rng.random() < 0.6),
        anchor=bool(rng.random() < 0.4),
        descending=bool(rng.random() < 0.3),
        arrival=int(rng.integers(0, 4)),
        w1=_relay(rng, n),
        w2=_relay(rng, n),
    )


def test_law_step_is_agents_law_step_bit_for_bit() -> None:
    rng = np.random.default_rng(17)
    out = np.zeros(fastlaw.NS)
    me_row = np.zeros(fastlaw.NS)
    branches: set[tuple[int, int, bool]] = set()
    limits: set[str] = set()  # whether keep_connected cut a step short
    ahead: set[str] = set()  # whether relay_ahead moved a relay
    slots: set[str] = set()  # whether a robot of the direct fold knew z_1 (its slot)
    pushes: set[str] = set()  # whether the push agreement moved a line robot otherwise
    rejoins: set[str] = set()  # what a latecomer did: held its place, went to a site, took it
    holds: set[str] = set()  # whether a held neighbour cut a step short
    quiets: set[str] = set()  # whether a quiet neighbour's lost witness changed the step
    for _ in range(20_000):
        n = int(rng.integers(2, 30))
        p = LawParams(
            n=n, s1=float(rng.choice([1.0, 1.3])), s2=float(rng.choice([1.0, 0.7])), T=0.1,
            v0=0.2, vmax=float(rng.choice([2.0, 0.05])), settle_steps=int(rng.integers(1, 4)),
            settle_tol=float(rng.choice([0.002, 5.0])), phi_tol=1e-4,
            cross_tol=0.1, gain=float(rng.choice([1.0, 0.8])), keep_count=bool(rng.random() < 0.5),
            anchor=str(rng.choice(ANCHORS)), gamma=str(rng.choice(GAMMAS)),
            row_change=str(rng.choice(ROW_CHANGES)), keep_connected=bool(rng.random() < 0.5),
            r=float(rng.choice([1.0, 3.0, 6.0])), link_margin=float(rng.choice([0.0, 0.2])),
            agreement=str(rng.choice(AGREEMENTS)), relay_ahead=bool(rng.random() < 0.5),
            fold=str(rng.choice(FOLDS)), rejoin=bool(rng.random() < 0.5),
        )  # fmt: skip
        me = _broadcast(rng, n, None)
        state = AgentState(int(rng.integers(0, n)), me, int(rng.integers(0, 4)))
        x, y = (float(v) for v in rng.uniform(-3, 3, size=2))
        others = np.delete(np.arange(n + 5), state.id)
        ids = rng.choice(others, size=int(rng.integers(0, min(12, n + 4))), replace=False)
        nbs = [
            NeighbourMsg(int(j), *(float(v) for v in rng.uniform(-3, 3, size=2)),
                         _broadcast(rng, n, me))
            for j in ids
        ]  # fmt: skip
        free_ids = np.setdiff1d(others, ids) if rng.random() < 0.5 else others
        held = [
            NeighbourMsg(int(j), *(float(v) for v in rng.uniform(-3, 3, size=2)),
                         _broadcast(rng, n, me))
            for j in np.sort(rng.choice(free_ids, size=min(int(rng.integers(0, 4)), len(free_ids)),
                                        replace=False))
        ] if rng.random() < 0.4 else []  # fmt: skip
        quiet = [h.id for h in held if rng.random() < 0.5]
        ref = step(state, x, y, nbs, p, held, quiet)
        late = me.stage == 1 and me.N == 0 and any(m.shared.stage == 2 for m in nbs)
        if p.rejoin and p.fold == "direct" and late:
            plain = step(state, x, y, nbs, replace(p, rejoin=False), held, quiet)
            moved = (ref.vx, ref.vy) != (plain.vx, plain.vy)
            rejoins.add("took" if ref.state.shared.N else "went" if moved else "held")
            relayed = any(m.shared.w1 is not None and m.shared.w1.hops < n for m in nbs)
            if not relayed and (moved or ref.state.shared.N):
                rejoins.add("site 1 from the lattice")  # no relay of z_1: agents.law.lattice_origin
        if p.rejoin and p.fold == "direct" and me.N > 0 and ref.state.shared.N == 0:
            rejoins.add("yielded")  # its ID held by a robot of stage two with a lower id
        if p.rejoin and p.fold == "direct" and me.stage == 1 and ref.state.shared.stage == 1:
            joined = step(state, x, y, nbs, replace(p, rejoin=False), held, quiet).state.shared
            if joined.stage == 2 and joined.N > 0:
                rejoins.add("off the line")  # it would join away from where the line put N
        if p.rejoin and p.fold == "direct" and me.stage == 1 and me.N > 0 and held:
            if step(state, x, y, nbs, p).state.shared.N != ref.state.shared.N:
                rejoins.add("kept its ID")  # no alpha, a silent neighbour held: not the left end
        if p.rejoin and p.fold == "direct" and me.stage == 2 and not (me.N == 1 and me.xi == 1):
            sources = sorted((m.shared.w1.hops, m.id, m) for m in nbs if m.shared.w1 is not None)
            if sources and sources[0][0] < n and sources[0][2].shared.stage == 1:
                if sources[0][2].shared.N == 0:
                    rejoins.add("relayed by a latecomer")  # its relay, not its K, psi, phi
        if p.keep_connected and held:
            unheld = step(state, x, y, nbs, p)
            holds.add("held" if (ref.vx, ref.vy) != (unheld.vx, unheld.vy) else "free")
        if p.keep_connected and quiet:
            heard_all = step(state, x, y, nbs, p, held)
            quiets.add("other" if (ref.vx, ref.vy) != (heard_all.vx, heard_all.vy) else "same")
        if p.fold == "direct" and me.stage == 2 and me.xi >= 2:
            known = any(m.shared.w1 is not None and m.shared.w1.hops < n for m in nbs)
            slots.add("known" if known else "unknown")
        if p.keep_connected:
            free = step(state, x, y, nbs, replace(p, keep_connected=False))
            limits.add("held" if (ref.vx, ref.vy) != (free.vx, free.vy) else "free")
        if p.agreement == "push" and me.stage == 1:
            averaged = step(state, x, y, nbs, replace(p, agreement="average"))
            pushes.add("other" if (ref.vx, ref.vy) != (averaged.vx, averaged.vy) else "same")
        if p.relay_ahead:
            plain = step(state, x, y, nbs, replace(p, relay_ahead=False)).state.shared
            ahead.add("moved" if plain != ref.state.shared else "same")
        nbs.sort(key=lambda m: m.id)
        m = len(nbs)
        nb_sh = np.zeros((max(m, 1), fastlaw.NS))
        for a, msg in enumerate(nbs):
            fastlaw.pack(msg.shared, nb_sh[a])
        fastlaw.pack(me, me_row)
        arrays = (
            np.array([msg.id for msg in nbs] or [0], dtype=np.int64),
            np.array([msg.x for msg in nbs] or [0.0]), np.array([msg.y for msg in nbs] or [0.0]),
            nb_sh, m,
        )  # fmt: skip
        if held or rng.random() < 0.5:
            vx, vy, calm = fastlaw.law_step_held(
                state.id, me_row, state.calm_steps, x, y, *arrays,
                np.array([h.id for h in held] or [0], dtype=np.int64),
                np.array([h.x for h in held] or [0.0]), np.array([h.y for h in held] or [0.0]),
                np.array([1.0 if h.id in quiet else 0.0 for h in held] or [0.0]),
                len(held), fastlaw.params_vector(p), out,
            )  # fmt: skip
        else:
            vx, vy, calm = fastlaw.law_step(
                state.id, me_row, state.calm_steps, x, y, *arrays, fastlaw.params_vector(p), out
            )
        assert (vx, vy, calm) == (ref.vx, ref.vy, ref.state.calm_steps)
        assert fastlaw.unpack(out) == ref.state.shared
        branches.add((me.stage, min(me.xi, 2), me.anchor))
    assert len(branches) == 6  # stage one, stage two in row 1, anchors and members below
    assert limits == {"held", "free"}
    assert ahead == {"moved", "same"}
    assert slots == {"known", "unknown"}
    assert pushes == {"other", "same"}
    assert rejoins == {"held", "went", "took", "yielded", "off the line", "kept its ID",
                       "relayed by a latecomer", "site 1 from the lattice"}  # fmt: skip
    assert holds == {"held", "free"}
    assert quiets == {"other", "same"}


def _compare(
    config_path: Path, overrides: list[str], tmp_path: Path | None = None
) -> tuple[float, bool]:
    """Run both engines; check the summaries (and logs) agree; the position gap, formed."""
    runs = []
    for engine in ("reference", "fast"):
        config = load_config(config_path, [*overrides, f'run.engine="{engine}"'])
        out = None if tmp_path is None else tmp_path / engine
        runs.append((run_sim(config, out), out))
    (ref, ref_out), (fast, fast_out) = runs
    assert fast["engine"] == "fast" and ref["engine"] == "reference"
    for key in ("ids", "rows", "robot_rows", "K", "stage_two_at", "formed", "time_to_form",
                "steps", "stop_reason", "connected", "disconnected_at", "messages",
                "agreed_at", "aligned_at", "counted_at", "phases"):  # fmt: skip
        assert fast[key] == ref[key], key
    gap = float(np.abs(np.array(fast["final_positions"]) - np.array(ref["final_positions"])).max())
    assert gap <= 1e-9
    if ref_out is not None and fast_out is not None:
        assert (ref_out / "log.msgpack").read_bytes() == (fast_out / "log.msgpack").read_bytes()
    return gap, bool(ref["formed"])


@pytest.mark.parametrize("name", ["paper_fig2", "paper_fig3"])
def test_paper_figures_are_the_same_runs_and_the_same_logs(name: str, tmp_path: Path) -> None:
    assert _compare(CONFIGS / f"{name}.toml", [], tmp_path) == (0.0, True)


@pytest.mark.parametrize(
    ("n", "agreement"), [(14, "average"), (30, "average"), (30, "chain"), (30, "push")]
)
def test_the_direct_fold_forms_the_same_run_on_both_engines(n: int, agreement: str) -> None:
    overrides = [f"swarm.n={n}", 'agent.variant="robust"', 'agent.fold="direct"',
                 f'agent.agreement="{agreement}"', "run.duration=200.0"]  # fmt: skip
    assert _compare(CONFIGS / "scale.toml", overrides) == (0.0, True)


def test_fifty_random_cases_are_the_same_runs() -> None:
    rng = np.random.default_rng(2026)
    gaps, formed = [], 0
    for case in range(50):
        n = int(np.exp(rng.uniform(np.log(2), np.log(200))))
        side = math.sqrt(n / float(rng.uniform(0.3, 0.6)))
        lo = int(rng.integers(1, n + 1))
        overrides = [
            f"seed={case}",
            f"swarm.n={n}",
            f"swarm.area=[{side:.3f}, {side:.3f}]",
            f"swarm.K0=[{lo}, {int(rng.integers(lo, n + 1))}]",
            f"params.s2={float(rng.choice([1.0, 1.5])):.1f}",
            f'agent.variant="{"robust" if case % 2 else "paper"}"',
            f"agent.gain={1.0 if case % 4 < 2 else 0.8}",
            f"agent.keep_connected={'true' if case % 3 else 'false'}",
            f"agent.relay_ahead={'true' if case % 5 else 'false'}",
            f'agent.fold="{"direct" if case % 7 in (1, 3) else "paper"}"',
            f"run.duration={45.0 if n <= 30 else 8.0}",
        ]
        gap, was_formed = _compare(CONFIGS / "paper_fig2_fixedK.toml", overrides)
        gaps.append(gap)
        formed += was_formed
    assert max(gaps) == 0.0  # bit for bit, not only within 1e-9
    assert formed >= 10  # stage two and the formed verdict are compared too
