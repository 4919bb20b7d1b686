"""The event simulator: clocks, the faulty channel and the nemesis in virtual time."""

from pathlib import Path

import numpy as np
import pytest

from zenform.experiments.run.config import load_config
from zenform.experiments.run.scenario import channel_of, clocks_of
from zenform.experiments.run.simulate import run_sim
from zenform.world.formation import fit_lattice
from zenform.world.runlog import DELIVERED, DUPLICATE, LOG_NAME, LOST, read_log

CONFIGS = Path(__file__).resolve().parents[1] / "experiments" / "configs"
FIG2 = CONFIGS / "paper_fig2.toml"
FAULTS = CONFIGS / "faults"


def decisions(out: Path) -> list[tuple]:
    rows = []
    for r in read_log(out / LOG_NAME).of_kind("deliveries"):
        rows += list(
            zip(r["sender"], r["receiver"], r["seq"], r["outcome"], r["delay"], strict=True)
        )
    return rows


def test_fault_free_async_forms_as_the_synchronous_system_does():
    sync = run_sim(load_config(FIG2), None)
    events = run_sim(load_config(FIG2, ['run.mode="async"']), None)
    assert sync["rows"] == events["rows"] == [6, 6, 2]
    assert events["formed"] and events["time_to_form"] == sync["time_to_form"]
    # aligned clocks and no delay: each robot uses the paper's p_j(kT), up to the rounding
    # of carrying positions forward, so the two end on the same lattice, within tolerance
    gap = np.abs(np.array(sync["final_positions"]) - np.array(events["final_positions"]))
    assert gap.max() < sync["formed_tolerance"]


def test_the_same_seed_gives_the_same_decisions_and_final_positions(tmp_path):
    sets = ["faults.loss=0.2", "faults.delay=0.03", "faults.jitter=0.02", "faults.duplicate=0.05",
            "run.duration=20.0"]  # fmt: skip
    runs = [run_sim(load_config(FAULTS / "loss-10.toml", sets), tmp_path / f"r{i}") for i in (0, 1)]
    first, second = decisions(tmp_path / "r0"), decisions(tmp_path / "r1")
    assert len(first) > 10_000
    assert first == second
    assert runs[0]["final_positions"] == runs[1]["final_positions"]
    outcomes = {o for *_, o, _ in first}
    assert outcomes == {DELIVERED, LOST, DUPLICATE}
    other = run_sim(load_config(FAULTS / "loss-10.toml", [*sets, "seed=8"]), tmp_path / "r2")
    assert decisions(tmp_path / "r2") != first
    assert other["final_positions"] != runs[0]["final_positions"]


def test_every_logged_decision_is_the_channels_answer_for_its_link_and_seq(tmp_path):
    config = load_config(FAULTS / "loss-30.toml", ["run.duration=10.0"])
    run_sim(config, tmp_path / "run")
    fresh = channel_of(config)  # asked one link at a time, in another order
    logged = decisions(tmp_path / "run")
    for sender, receiver, seq, outcome, _ in reversed(logged[::7]):
        fate = fresh.send(sender, np.array([receiver]), seq, 0.0)
        assert (outcome == LOST) == (len(fate.lost) == 1)
    lost = sum(o == LOST for *_, o, _ in logged) / len(logged)
    assert abs(lost - 0.3) < 0.02


def test_each_robot_samples_with_its_own_skewed_period(tmp_path):
    config = load_config(FAULTS / "clock-skew.toml", ["run.duration=20.0", "clocks.jitter=0.0"])
    run_sim(config, tmp_path / "run")
    intervals: dict[int, list[float]] = {}
    for r in read_log(tmp_path / "run" / LOG_NAME).of_kind("timing"):
        intervals.setdefault(r["agent"], []).append(r["interval"])
    rates = [c.rate for c in clocks_of(config)]
    assert max(rates) - min(rates) > 0.1  # drawn within +-10 %
    for robot, rate in enumerate(rates):
        assert np.median(intervals[robot]) == pytest.approx(0.1 * (1 + rate), rel=1e-6)


def test_a_robot_killed_and_restarted_during_stage_one_does_not_stop_the_swarm(tmp_path):
    # the averages' stage one lasts past the restart (with the push it is over by 10 s)
    config = load_config(FAULTS / "crash-restart.toml", ['agent.agreement="average"'])
    summary = run_sim(config, tmp_path / "run")
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["stage_two_at"] > 15.0  # the restart (t = 15 s) came in stage one
    events = list(read_log(tmp_path / "run" / LOG_NAME).of_kind("nemesis"))
    assert [(e["t"], e["agent"], e["phase"]) for e in events] == [
        (10.0, 3, "down"),
        (15.0, 3, "up"),
    ]


def test_after_a_permanent_crash_the_survivors_cruise_as_one_counted_line(tmp_path):
    # The documented behaviour (docs/robustness.md): stage two starts when the rightmost
    # robot counts N = n, so n - 1 survivors align, count 1..n-1 and go on as a line.
    # With the averages stage one lasts past the kill at 10 s (the push's ends at 8 s).
    kill = 'faults.events=[{kind = "kill", at = 10.0, robots = [3]}]'
    sets = [kill, "run.duration=150.0", 'agent.agreement="average"']
    config = load_config(FAULTS / "crash-restart.toml", sets)
    summary = run_sim(config, tmp_path / "run")
    assert not summary["formed"]
    survivors = [i for i in range(14) if i != 3]
    assert sorted(summary["ids"][i] for i in survivors) == list(range(1, 14))
    assert all(summary["robot_rows"][i] == 1 for i in survivors)
    line = fit_lattice(np.array(summary["final_positions"])[survivors], 1.0, 1.0, 13)
    assert line.rows == (13,) and line.error < 0.05
    dead = np.array(summary["final_positions"][3])
    assert np.hypot(*(line.sites.mean(axis=0) - dead)) > 15.0  # left where it died


def test_after_a_permanent_crash_in_stage_two_the_survivors_keep_their_ids():
    # The robust defaults: the push's stage two has begun when robot 3 dies for good; its
    # site stays empty (docs/algorithm.md, "Holding a silent neighbour"), no ID is taken
    # twice and none of the survivors takes the dead robot's.
    kill = 'faults.events=[{kind = "kill", at = 10.0, robots = [3]}]'
    summary = run_sim(load_config(FAULTS / "crash-restart.toml", [kill, "run.duration=60.0"]), None)
    assert summary["stage_two_at"] < 10.0 and not summary["formed"]
    survivors = [summary["ids"][i] for i in range(14) if i != 3]
    assert sorted([*survivors, summary["ids"][3]]) == list(range(1, 15))


def test_a_partition_during_stage_one_heals_and_the_swarm_forms(tmp_path):
    summary = run_sim(load_config(FAULTS / "partition.toml"), tmp_path / "run")
    assert summary["formed"] and summary["rows"] == [6, 6, 2]
    assert summary["messages"]["dropped"] > 0


def test_a_paused_robot_keeps_its_last_command(tmp_path):
    pause = 'faults.events=[{kind = "pause", at = 5.0, robots = [2], duration = 2.0}]'
    run_sim(load_config(FAULTS / "base-n14.toml", [pause, "run.duration=12.0"]), tmp_path / "run")
    poses = {
        r["k"]: (r["x"][2], r["y"][2])
        for r in read_log(tmp_path / "run" / LOG_NAME).of_kind("pose")
    }
    steps = [np.subtract(poses[k + 1], poses[k]) for k in range(52, 68)]  # inside the pause
    assert np.allclose(steps, steps[0], atol=1e-12)
    timing = [
        r["t"] for r in read_log(tmp_path / "run" / LOG_NAME).of_kind("timing") if r["agent"] == 2
    ]
    assert not [t for t in timing if 5.0 <= t < 7.0]  # it did not sample while paused


def test_the_robust_variant_forms_under_loss_where_the_papers_robot_does_not():
    sets = ["faults.loss=0.1", "run.duration=120.0"]
    paper = run_sim(load_config(FAULTS / "loss-10.toml", [*sets, 'agent.variant="paper"']), None)
    robust = run_sim(load_config(FAULTS / "loss-10.toml", [*sets, 'agent.variant="robust"']), None)
    assert robust["formed"] and not paper["formed"]


def test_a_robot_killed_and_restarted_in_the_pushs_stage_two_is_held_and_rejoins():
    # With agreement = "push" stage two starts before the kill at 10 s. In seed 6 robot 3
    # dies while the others fly to their sites and, held by nobody, is left out of range
    # at 12.4 s (docs/robustness.md: seed 4 until keep_connected's slide, branch kcslide,
    # moved its stage two to 10.2 s). With hold it is kept in range, and with rejoin the
    # restarted robot (stage one, no ID) takes the site left vacant. The reference
    # engine, the specification (tests/test_fastevents.py runs the fast one against it).
    push = ['agent.agreement="push"', 'run.engine="reference"', "seed=6"]
    unheld = [*push, "agent.hold=0", "agent.rejoin=false", "run.duration=20.0"]
    before = run_sim(load_config(FAULTS / "crash-restart.toml", unheld), None)
    assert before["stage_two_at"] < 10.0 and not before["connected"]
    held = [*push, "agent.hold=150", "agent.rejoin=true", "run.duration=40.0"]  # the defaults
    after = run_sim(load_config(FAULTS / "crash-restart.toml", held), None)
    assert after["formed"] and after["connected"] and after["rows"] == [6, 6, 2]
    assert sorted(after["ids"]) == list(range(1, 15))


def test_seven_robots_restarted_at_once_in_stage_two_with_z1_among_them_rejoin():
    # Robots 0-6 die at 10 s, in the push's stage two (from 8 s), and restart at 15 s;
    # robot 6 was z_1, so the survivors' relay of it has run out by 14 s. The restarted
    # robots seek site 1 where the lattice of the survivors puts it; the first inside its
    # cell is z_1 again, and the others take the vacant sites from its relay. Without
    # that every latecomer held its place: not formed by 200 s (docs/robustness.md).
    kill = (
        'faults.events=[{kind = "kill", at = 10.0, robots = [0, 1, 2, 3, 4, 5, 6], '
        "restart_after = 5.0}]"
    )
    sets = [kill, 'run.engine="reference"', "run.duration=40.0"]  # the robust defaults
    summary = run_sim(load_config(FAULTS / "crash-restart.toml", sets), None)
    assert summary["stage_two_at"] < 10.0
    assert summary["formed"] and summary["connected"] and summary["rows"] == [6, 6, 2]
    assert sorted(summary["ids"]) == list(range(1, 15))


# seeds whose stage two starts at 8.0-8.1 s, as the cut; without rejoin neither forms (their
# IDs are shared). 15 and 19 were, until the witness margin of keep_connected (branch
# n200s14) moved their stage two past the heal (22.5 and 21.0 s; both still form); 14
# was, until keep_connected's slide (branch kcslide) moved its stage two to 28.4 s
def test_a_side_cut_off_mid_count_brings_no_second_z1():
    # With the start hold the count of seed 17 runs from 7.8 s: the partition at 8 s cut
    # robot 12's left neighbour off before the count reached it, and 12 took N = 1, a
    # second z_1 that never yielded (error 8.7 m at 200 s). It now waits while it holds
    # the silent robot on its left (agents.law.cut_off_left).
    config = load_config(FAULTS / "partition.toml", ["seed=17", "run.duration=200.0"])
    summary = run_sim(config, None)
    assert summary["counted_at"] < 8.0 < summary["stage_two_at"]  # cut off mid-count
    assert summary["formed"] and sorted(summary["ids"]) == list(range(1, 15))


@pytest.mark.parametrize("seed", [1, 2])
def test_a_side_cut_off_in_the_pushs_stage_one_keeps_its_ids_and_the_swarm_forms(seed):
    # With the push stage two starts at 8 s, as the partition cuts robots 0-4 off. The
    # side left in stage one counted its line again (robots that lost their left
    # neighbour took N = 1) and entered stage two at the heal with a second and third
    # z_1: two lattices and shared IDs. With rejoin a robot that holds a silent
    # neighbour keeps its ID, so every ID is one robot's at the heal (docs/algorithm.md).
    # The partition's time is the robot's without a start hold (1 s later with the default).
    sets = ['agent.agreement="push"', 'run.engine="reference"', f"seed={seed}",
            "agent.hold=150", "agent.rejoin=true", "agent.start_hold=0",
            "run.duration=60.0"]  # fmt: skip
    summary = run_sim(load_config(FAULTS / "partition.toml", sets), None)
    assert summary["stage_two_at"] < 8.5
    assert summary["formed"] and summary["connected"] and summary["rows"] == [6, 6, 2]
    assert sorted(summary["ids"]) == list(range(1, 15))
