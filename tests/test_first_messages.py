"""analysis.first_messages: the long start links whose first broadcasts were lost, counted."""

from pathlib import Path

import numpy as np

from zenform.experiments.analysis.first_messages import main, unheard_runs

SCALE = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "scale.toml"
ASYNC = ['run.mode="async"', "swarm.n=200", "seed=3"]


def test_without_loss_every_long_link_is_heard_and_with_total_loss_none_is():
    links, runs = unheard_runs(SCALE, ASYNC, 6)
    assert links > 50 and len(runs) == 2 * links and not runs.any()
    links_lost, runs_lost = unheard_runs(SCALE, [*ASYNC, "faults.loss=1.0"], 6)
    assert links_lost == links and np.all(runs_lost == 6)


def test_runs_of_lost_first_broadcasts_thin_out_as_the_loss_draws_say():
    _, runs = unheard_runs(SCALE, [*ASYNC, "faults.loss=0.5"], 4)
    # each broadcast lost with probability 0.5: about half the directions lose the first
    share = np.count_nonzero(runs >= 1) / len(runs)
    assert 0.4 < share < 0.6
    assert np.count_nonzero(runs >= 2) < np.count_nonzero(runs >= 1)


def test_the_command_prints_a_row_for_each_hold(capsys):
    assert main([str(SCALE), "--seeds", "2", *[f"--set={s}" for s in ASYNC[:2]]]) == 0
    out = capsys.readouterr().out
    assert "links longer than 2 rho" in out and "| 10 | 0.000 | 0 |" in out
