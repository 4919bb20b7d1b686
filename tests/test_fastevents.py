"""The fast event simulator against the reference: the same runs, event for event, bit for bit.

Each case runs both engines on the same settings, channel and log, and compares what
they return (steps, time, reason, every robot's variables: IDs, rows, K), what the
tracker measured (stage-two start, formed, time to form, the fit, the message counts,
the disconnection) and the log they wrote, byte for byte: the same positions every
period, the same variables, the same channel decisions (sender, receiver, seq,
outcome, delay), the same timing and nemesis records.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from zenform.agents.neighbours import NeighbourTable
from zenform.experiments.run.config import Config, load_config
from zenform.experiments.run.scenario import channel_of
from zenform.experiments.run.simulate import event_settings, initial_conditions, law_params
from zenform.world.asyncworld import RunResult
from zenform.world.eventsim import EventSettings, EventSimulator
from zenform.world.fastevents import FastEventSimulator
from zenform.world.runlog import DUPLICATE, LOST, LogWriter, read_log

CONFIGS = Path(__file__).resolve().parents[1] / "experiments" / "configs"
BASE = CONFIGS / "faults" / "base-n30.toml"


def _settings(config: Config) -> EventSettings:
    return event_settings(config, initial_conditions(config), law_params(config), stride=3)


def _run(engine: type, config: Config, log_path: Path) -> RunResult[Any]:
    with LogWriter(log_path) as log:
        return engine(_settings(config), channel_of(config), log).run()


def assert_same_run(config: Config, tmp_path: Path) -> tuple[RunResult[Any], bytes]:
    """Run both engines on `config`; everything they return and log must be equal."""
    ref = _run(EventSimulator, config, tmp_path / "reference.msgpack")
    fast = _run(FastEventSimulator, config, tmp_path / "fast.msgpack")
    assert (fast.steps, fast.t, fast.reason) == (ref.steps, ref.t, ref.reason)
    assert fast.shared == ref.shared  # IDs N, rows xi, K, every variable
    a, b = ref.tracker, fast.tracker
    assert (b.stage_two_at, b.formed, b.time_to_form) == (a.stage_two_at, a.formed, a.time_to_form)
    assert (b.sent, b.delivered, b.dropped) == (a.sent, a.delivered, a.dropped)
    assert b.disconnected_at == a.disconnected_at
    assert a.fit is not None and b.fit is not None
    assert (b.fit.rows, b.fit.error) == (a.fit.rows, a.fit.error)
    assert np.abs(fast.positions - ref.positions).max() <= 1e-9
    assert np.array_equal(fast.positions, ref.positions)  # in fact bit for bit
    assert len(b.trajectory) == len(a.trajectory)
    assert all(np.array_equal(p, q) for p, q in zip(a.trajectory, b.trajectory, strict=True))
    logged = (tmp_path / "reference.msgpack").read_bytes()
    assert (tmp_path / "fast.msgpack").read_bytes() == logged
    return ref, logged


def test_a_robot_killed_in_the_pushs_stage_two_is_held_the_same_on_both_engines(tmp_path):
    # tests/test_eventsim.py's crash-restart of seed 6: robot 3 dies at 10 s in stage two
    # and is held by the robots flying to their sites, then restarts at 15 s and rejoins
    sets = ['agent.agreement="push"', "agent.hold=150", "agent.rejoin=true", "seed=6",
            "run.duration=20.0"]  # fmt: skip
    ref, _ = assert_same_run(load_config(CONFIGS / "faults" / "crash-restart.toml", sets), tmp_path)
    assert ref.tracker.stage_two_at < 10.0 and ref.tracker.disconnected_at is None


def _decisions(log: Path) -> list[tuple]:
    rows = []
    for r in read_log(log).of_kind("deliveries"):
        rows += zip(r["sender"], r["receiver"], r["seq"], r["outcome"], r["delay"], strict=True)
    return rows


@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("paper_fig2.toml", ['run.mode="async"']),
        ("paper_fig2.toml", ['run.mode="async"', 'clocks.phase="random"']),
        ("paper_fig3.toml", ['run.mode="async"', 'clocks.phase="random"']),
    ],
)
def test_the_paper_figures_run_the_same_on_both_engines(name, sets, tmp_path):
    ref, _ = assert_same_run(load_config(CONFIGS / name, sets), tmp_path)
    assert ref.tracker.formed and ref.reason == "formed"  # the whole run, to its formation


@pytest.mark.parametrize("agreement", ["average", "chain", "push"])
def test_the_direct_fold_forms_at_20_percent_loss_the_same_on_both_engines(agreement, tmp_path):
    sets = ['agent.variant="robust"', 'agent.fold="direct"', f'agent.agreement="{agreement}"',
            "faults.loss=0.2", "run.duration=150.0"]  # fmt: skip
    ref, _ = assert_same_run(load_config(BASE, sets), tmp_path)
    assert ref.tracker.formed
    assert ref.tracker.disconnected_at is None


def test_a_faulty_run_logs_every_kind_of_decision_the_same(tmp_path):
    sets = ["faults.loss=0.2", "faults.delay=0.03", "faults.jitter=0.02",
            "faults.duplicate=0.05", "faults.reorder=0.1", "run.duration=8.0"]  # fmt: skip
    assert_same_run(load_config(CONFIGS / "faults" / "loss-10.toml", sets), tmp_path)
    decisions = _decisions(tmp_path / "fast.msgpack")
    assert len(decisions) > 5000
    assert {o for *_, o, _ in decisions} == {0, LOST, DUPLICATE}
    assert any(d is not None and d > 0 for *_, d in decisions)
    assert any(d == 0.0 for *_, d in decisions)  # reordered: at once


def _late_and_copied(
    rng: np.random.Generator, chance: float, dists: list[str], delay: float, jitter: float
) -> list[str]:
    """Random delays (with `chance`, up to `delay` and `jitter` s), reordering, duplicates."""
    sets = []
    if rng.random() < chance:
        dist = rng.choice(dists)
        sets += [f"faults.delay={rng.uniform(0, delay):.3f}", f'faults.delay_dist="{dist}"',
                 f"faults.jitter={rng.uniform(0, jitter):.3f}"]  # fmt: skip
    for key in ("reorder", "duplicate"):
        if rng.random() < 0.3:
            sets.append(f"faults.{key}={rng.uniform(0, 0.3):.3f}")
    return sets


def _random_case(rng: np.random.Generator, case: int) -> list[str]:
    """A random event-mode config: swarm, variant, faults, clocks and nemesis."""
    n = [2, 3, 5, 8, 12, 20, 30, 45][case % 8] if case < 28 else [100, 200][case % 2]
    duration = float(rng.uniform(2.0, 6.0)) if n < 100 else 2.0
    side = math.sqrt(n / 0.37)
    k = int(rng.integers(1, n + 1))
    sets = [f"seed={1000 + case}", f"swarm.n={n}", f"swarm.K0=[{k},{k}]",
            f"swarm.area=[{side:.3f},{side:.3f}]", f"run.duration={duration:.2f}",
            "run.stop_when_formed=false", f"run.metric_period={rng.choice([0.5, 1.0])}",
            f'agent.variant="{rng.choice(["paper", "robust"])}"',
            f"agent.start_hold={(0, 3, 10, 25)[case % 4]}"]  # fmt: skip
    if rng.random() < 0.5:
        sets += [f"agent.ttl={int(rng.integers(1, 25))}", f"agent.gain={rng.uniform(0.3, 1):.3f}",
                 f"agent.extrapolate={str(rng.random() < 0.7).lower()}",
                 f"agent.dedup={str(rng.random() < 0.7).lower()}",
                 f"agent.keep_count={str(rng.random() < 0.5).lower()}",
                 f"agent.pose_weight={rng.uniform(0.1, 1):.3f}"]  # fmt: skip
    if case % 5 == 0:
        return sets  # fault-free
    if rng.random() < 0.6:
        sets.append(f"faults.loss={rng.uniform(0, 0.4):.3f}")
    if rng.random() < 0.3:
        sets.append(f"faults.burst={{p = {rng.uniform(0.01, 0.3):.3f}, r = 0.4, h = 0.1}}")
    sets += _late_and_copied(rng, 0.6, ["uniform", "normal", "pareto"], 0.08, 0.06)
    if rng.random() < 0.3:
        sets.append(f"faults.pose_noise={rng.uniform(0, 0.01):.4f}")
    if rng.random() < 0.5:
        sets += [f"clocks.skew={rng.uniform(0, 0.1):.3f}",
                 f"clocks.jitter={rng.uniform(0, 0.3):.3f}"]  # fmt: skip
    if rng.random() < 0.6:
        sets.append('clocks.phase="random"')
    events = []
    robots = rng.choice(n, size=max(1, n // 3), replace=False).tolist()
    at = float(rng.uniform(0, duration / 2))
    length = round((duration - at) * 0.6, 2)  # healed before the end
    kind = rng.choice(["kill", "kill-restart", "pause", "partition"]) if n > 1 else "pause"
    if kind == "kill":
        events.append(f'{{kind = "kill", at = {at:.2f}, robots = {robots}}}')
    elif kind == "kill-restart":
        events.append(
            f'{{kind = "kill", at = {at:.2f}, robots = {robots}, restart_after = {length}}}'
        )
    elif rng.random() < 0.7:
        events.append(f'{{kind = "{kind}", at = {at:.2f}, robots = {robots}, duration = {length}}}')
    if events:
        sets.append(f"faults.events=[{', '.join(events)}]")
    return sets


@pytest.mark.parametrize("case", range(30))
def test_random_event_runs_are_the_same_on_both_engines(case, tmp_path):
    sets = _random_case(np.random.default_rng(case), case)
    assert_same_run(load_config(BASE, sets), tmp_path)


def test_the_random_cases_cover_both_variants_every_fault_clock_and_nemesis():
    keys = " ".join(" ".join(_random_case(np.random.default_rng(c), c)) for c in range(30))
    wanted = ['"paper"', '"robust"', "faults.loss", "faults.burst", '"uniform"', '"normal"',
              '"pareto"', "faults.reorder", "faults.duplicate", "faults.pose_noise",
              '"partition"', '"pause"', "restart_after", "clocks.skew", "clocks.jitter",
              'clocks.phase="random"', "agent.ttl", "agent.dedup=false",
              "agent.extrapolate=false", "swarm.n=2 ", "swarm.n=200 "]  # fmt: skip
    assert [w for w in wanted if w not in keys + " "] == []
    assert keys.count('kind = "kill"') > keys.count("restart_after")  # kills for good too


def _hold_case(rng: np.random.Generator, case: int) -> list[str]:
    """A random event-mode config of the robust robot that holds silent neighbours.

    Silence of every kind: robots killed (for good, or restarted: a fresh table), paused
    (a receiver that samples nothing for a while), cut off, and loss, bursts, delays
    (late messages), duplicates (dropped by dedup, which does not let a held robot go).
    A hold of 20 periods past a short ttl runs out within the run; 150 does not.
    """
    n = [2, 3, 5, 8, 14, 20, 30, 45, 60][case % 9]
    duration = float(rng.uniform(4.0, 9.0)) if n <= 30 else float(rng.uniform(3.0, 5.0))
    side = math.sqrt(n / 0.37)
    k = int(rng.integers(1, n + 1))
    sets = [f"seed={2000 + case}", f"swarm.n={n}", f"swarm.K0=[{k},{k}]",
            f"swarm.area=[{side:.3f},{side:.3f}]", f"run.duration={duration:.2f}",
            "run.stop_when_formed=false", 'agent.variant="robust"',
            f"agent.hold={rng.choice([20, 20, 150])}", f"agent.ttl={rng.choice([3, 5, 10, 20])}",
            f'agent.agreement="{rng.choice(["push", "average"])}"',
            f"agent.rejoin={str(rng.random() < 0.5).lower()}",
            f"agent.dedup={str(rng.random() < 0.8).lower()}",
            f"agent.extrapolate={str(rng.random() < 0.8).lower()}"]  # fmt: skip
    if rng.random() < 0.7:
        sets.append(f"faults.loss={rng.uniform(0, 0.5):.3f}")
    if rng.random() < 0.3:
        sets.append(f"faults.burst={{p = {rng.uniform(0.05, 0.3):.3f}, r = 0.3, h = 0.1}}")
    sets += _late_and_copied(rng, 0.4, ["uniform", "pareto"], 0.1, 0.08)
    if rng.random() < 0.5:
        sets += ['clocks.phase="random"', f"clocks.jitter={rng.uniform(0, 0.3):.3f}"]
    robots = rng.choice(n, size=max(1, n // 3), replace=False).tolist()
    at = float(rng.uniform(0.5, duration / 3))
    length = round(float(rng.uniform(0.5, 0.6 * (duration - at))), 2)
    kind = ["kill", "kill-restart", "partition", "pause"][case % 4] if n > 2 else "pause"
    if kind == "kill":
        event = f'{{kind = "kill", at = {at:.2f}, robots = {robots}}}'
    elif kind == "kill-restart":
        event = f'{{kind = "kill", at = {at:.2f}, robots = {robots}, restart_after = {length}}}'
    else:
        event = f'{{kind = "{kind}", at = {at:.2f}, robots = {robots}, duration = {length}}}'
    return [*sets, f"faults.events=[{event}]"]


@pytest.fixture
def hold_counts(monkeypatch) -> dict[str, int]:
    """What the reference's tables did with holds in a test: counted as they run."""
    counts = {"held": 0, "expired": 0, "heard again": 0}
    held, put = NeighbourTable.held, NeighbourTable.put

    def counting_held(self: NeighbourTable, t: float) -> list:
        counts["expired"] += sum(1 for until, _ in self._held.values() if until <= t)
        out = held(self, t)
        counts["held"] += len(out)
        return out

    def counting_put(self: NeighbourTable, msg) -> None:
        was = msg.id in self._held
        put(self, msg)
        counts["heard again"] += was and msg.id not in self._held

    monkeypatch.setattr(NeighbourTable, "held", counting_held)
    monkeypatch.setattr(NeighbourTable, "put", counting_put)
    return counts


HOLD_CASES = 27


@pytest.mark.parametrize("case", range(HOLD_CASES))
def test_random_runs_that_hold_silent_neighbours_are_the_same_on_both_engines(
    case, tmp_path, hold_counts
):
    sets = _hold_case(np.random.default_rng(100 + case), case)
    assert_same_run(load_config(BASE, sets), tmp_path)
    assert hold_counts["held"] > 0  # every case holds someone, some time
