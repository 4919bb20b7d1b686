"""The phase times of summary.json: their definitions (world/phases.py), on real runs."""

from pathlib import Path

import numpy as np
import pytest

from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
from zenform.world.phases import MILESTONES, PHASES, StageOneView, agreed, phase_durations
from zenform.world.runlog import read_log

CONFIGS = Path(__file__).resolve().parents[1] / "experiments" / "configs"


def test_phases_add_up_to_the_time_to_form_in_milestone_order():
    marks = {"agreed_at": 4.0, "aligned_at": 60.0, "counted_at": 61.0, "stage_two_at": 64.0}
    phases = phase_durations(marks, 170.0)
    assert list(phases) == list(PHASES)
    assert phases == {"consensus": 4.0, "line": 56.0, "detection": 1.0, "count": 3.0,
                      "stage_two": 106.0}  # fmt: skip


def test_a_milestone_never_seen_takes_the_next_one_and_early_ones_wait():
    # calm never held everywhere at once: the line phase ends when the count starts
    phases = phase_durations(
        {"agreed_at": 5.0, "aligned_at": None, "counted_at": 30.0, "stage_two_at": 33.0}, 40.0
    )
    assert (phases["line"], phases["detection"]) == (25.0, 0.0)
    # counted before every robot was calm: the detection phase is empty, not negative
    phases = phase_durations(
        {"agreed_at": 5.0, "aligned_at": 20.0, "counted_at": 18.0, "stage_two_at": 22.0}, 30.0
    )
    assert (phases["line"], phases["detection"], phases["count"]) == (15.0, 0.0, 2.0)
    assert sum(phases.values()) == 30.0
    # calm everywhere before the agreement is no line: as if never seen
    phases = phase_durations(
        {"agreed_at": 50.0, "aligned_at": 0.1, "counted_at": 51.0, "stage_two_at": 52.0}, 60.0
    )
    assert (phases["consensus"], phases["line"], phases["detection"]) == (50.0, 1.0, 0.0)


def test_a_run_that_did_not_form_has_no_stage_two_time():
    phases = phase_durations(dict.fromkeys(MILESTONES, None) | {"agreed_at": 3.0}, None)
    assert phases == {"consensus": 3.0, "line": None, "detection": None, "count": None,
                      "stage_two": None}  # fmt: skip


def test_agreement_needs_one_K_and_a_narrow_spread_of_both_angles():
    def view(K: list[int], psi: list[float], phi: list[float]) -> StageOneView:
        zeros = np.zeros(len(K))
        return StageOneView(np.array(K), np.array(psi), np.array(phi), zeros != 0, zeros)

    assert agreed(view([6, 6], [1.0, 1.00005], [0.5, 0.5]))
    assert not agreed(view([6, 5], [1.0, 1.0], [0.5, 0.5]))
    assert not agreed(view([6, 6], [1.0, 1.0], [0.5, 0.5002]))
    assert not agreed(view([6, 6], [1.0, 1.0002], [0.5, 0.5]))


def test_paper_fig2_milestones_are_where_the_log_says(tmp_path: Path):
    # Every robot's variables are logged at every step (a full log of a 14-robot run):
    # each milestone is the first logged step at which its condition holds.
    summary = run_sim(load_config(CONFIGS / "paper_fig2.toml", ["run.log=full"]), tmp_path)
    assert summary["formed"]
    marks = [summary[m] for m in MILESTONES]
    assert all(m is not None for m in marks)
    assert marks == sorted(marks) and marks[-1] < summary["time_to_form"]
    assert sum(summary["phases"].values()) == pytest.approx(summary["time_to_form"])
    agents = list(read_log(tmp_path / "log.msgpack").of_kind("agents"))
    conditions = {
        "agreed_at": lambda a: len(set(a["K"])) == 1
        and np.ptp(a["psi"]) <= 1e-4 and np.ptp(a["phi"]) <= 1e-4,
        "aligned_at": lambda a: all(a["calm"]),
        "counted_at": lambda a: any(N > 0 for N in a["N"]),
        "stage_two_at": lambda a: 2 in a["stage"],
    }  # fmt: skip
    for name, holds in conditions.items():
        first = next(a["t"] for a in agents if holds(a))
        assert summary[name] == pytest.approx(first), name


def test_the_event_simulator_times_the_phases_under_loss():
    config = load_config(
        CONFIGS / "faults" / "base-n14.toml", ["faults.loss=0.2", "run.duration=200"]
    )
    summary = run_sim(config, None)
    assert summary["formed"]
    marks = [summary[m] for m in MILESTONES]
    assert all(m is not None for m in marks)
    assert sum(summary["phases"].values()) == pytest.approx(summary["time_to_form"])
