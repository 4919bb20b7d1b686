"""The paper's other patterns (docs/patterns.md): the triangle and the diamond."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from zenform.agents.law import LawParams, site_offset
from zenform.experiments.errors import ConfigError
from zenform.experiments.run.config import load_config
from zenform.experiments.run.launch import launch
from zenform.experiments.run.simulate import law_params, run_sim

PATTERNS = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "patterns"


def test_every_other_row_is_shifted_half_a_spacing() -> None:
    p = LawParams(n=12, s1=1.0, s2=0.5, T=0.1, v0=0.2, vmax=2.0, shift=0.5)
    sites = [site_offset(N, 4, p) for N in range(1, 13)]
    assert sites[:4] == [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)]
    assert sites[4:8] == [(0.5, 0.5), (1.5, 0.5), (2.5, 0.5), (3.5, 0.5)]
    assert sites[8] == (0.0, 1.0)
    rectangle = LawParams(n=12, s1=1.0, s2=0.5, T=0.1, v0=0.2, vmax=2.0)
    assert site_offset(6, 4, rectangle) == (1.0, 0.5)  # (2): no shift


def test_each_pattern_has_its_own_row_spacing_unless_given() -> None:
    triangle = load_config(PATTERNS / "triangle.toml")
    assert triangle.params.s2 == pytest.approx(math.sqrt(3.0) / 2.0)
    assert law_params(triangle).shift == 0.5
    assert load_config(PATTERNS / "diamond.toml").params.s2 == 0.5
    assert load_config(PATTERNS / "diamond.toml", ["params.s2=0.7"]).params.s2 == 0.7
    rectangle = load_config(PATTERNS / "triangle.toml", ['agent.law="rectangle"'])
    assert rectangle.params.s2 == 1.0 and law_params(rectangle).shift == 0.0


@pytest.mark.parametrize("sets", [['agent.variant="paper"'], ['agent.fold="paper"']])
def test_the_paper_fold_makes_rectangles_only(sets: list[str]) -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(PATTERNS / "triangle.toml", sets)
    assert caught.value.key == "agent.law" and "fold directly" in str(caught.value)


@pytest.mark.parametrize("law", ["triangle", "diamond"])
@pytest.mark.parametrize("mode", ["lockstep", "async"])
def test_both_engines_fold_the_pattern_alike(law: str, mode: str) -> None:
    """The compiled engine folds each pattern bit for bit as the reference does."""
    sets = [f'agent.law="{law}"', f'run.mode="{mode}"', "faults.loss=0.1" if mode == "async"
            else "seed=7"]  # fmt: skip
    summaries = [
        run_sim(load_config(PATTERNS / "triangle.toml", [*sets, f'run.engine="{engine}"']), None)
        for engine in ("reference", "fast")
    ]
    reference, fast = summaries
    assert reference["formed"] and reference["law"] == law
    assert reference["formation_error"] <= reference["formed_tolerance"]
    assert fast["final_positions"] == reference["final_positions"]
    assert fast["time_to_form"] == reference["time_to_form"]


def test_launched_in_lockstep_a_pattern_is_the_simulated_one(tmp_path: Path) -> None:
    """The shift travels in the world's setup: each robot's process folds the same pattern."""
    sets = ['run.mode="lockstep"', "run.duration=60.0", 'run.engine="reference"']
    config = load_config(PATTERNS / "triangle.toml", sets)
    simulated = run_sim(config, None)
    launched = launch(config, tmp_path / "launch", quiet=True, insecure=True)
    assert launched["formed"] and launched["law"] == "triangle"
    assert launched["final_positions"] == simulated["final_positions"]
    assert launched["steps"] == simulated["steps"]
