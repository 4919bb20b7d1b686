"""The compiled controller steps a swarm exactly as the reference one does."""

import math
from pathlib import Path

import pytest

from zenform.agents.controller import CompiledStep, Controller, Variant
from zenform.agents.law import step
from zenform.agents.neighbours import Heard
from zenform.agents.state import STAGE_RECTANGLE, AgentState
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import initial_conditions, law_params

ROOT = Path(__file__).resolve().parents[1]
STEPS = 600  # enough for paper_fig2's 14 robots to fold into rows


def _swarm(variant: Variant, compiled: bool) -> list[list[tuple[float, float, AgentState]]]:
    """Fig. 2's robots stepped in rounds by controllers: each step's (vx, vy, state) per robot.

    A robot hears, at each sample, the broadcasts its neighbours within r sent at the
    previous sample (T before: the ones meant for it); positions follow the commands.
    """
    config = load_config(ROOT / "experiments" / "configs" / "paper_fig2.toml")
    law, ic = law_params(config), initial_conditions(config)
    n, T, r = config.swarm.n, law.T, config.params.r
    robots = [
        Controller(
            AgentState.initial(i, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i])),
            law, variant, compiled=compiled,
        )
        for i in range(n)
    ]  # fmt: skip
    xy = [(float(x), float(y)) for x, y in ic.positions]
    last: list[Heard | None] = [None] * n
    history = []
    for k in range(STEPS):
        t = k * T
        for i, robot in enumerate(robots):
            for j, msg in enumerate(last):
                if msg is not None and j != i:
                    if (msg.x - xy[i][0]) ** 2 + (msg.y - xy[i][1]) ** 2 <= r * r:
                        robot.hear(msg)
        rows = []
        for i, robot in enumerate(robots):
            result = robot.sample(t, *xy[i])
            rows.append((result.vx, result.vy, result.state))
            last[i] = Heard(i, k, t, *xy[i], result.vx, result.vy, result.state.shared)
        xy = [(x + vx * T, y + vy * T) for (x, y), (vx, vy, _) in zip(xy, rows, strict=True)]
        history.append(rows)
    return history


@pytest.mark.parametrize("variant", [Variant("paper"), Variant("robust")], ids=lambda v: v.name)
def test_the_compiled_law_gives_every_command_and_state_bit_for_bit(variant: Variant):
    reference = _swarm(variant, compiled=False)
    compiled = _swarm(variant, compiled=True)
    for k, (want, got) in enumerate(zip(reference, compiled, strict=True)):
        assert got == want, f"step {k}"
    final = [state.shared for _, _, state in reference[-1]]
    assert all(b.stage == STAGE_RECTANGLE for b in final)  # stage two was reached and run
    assert len({b.xi for b in final}) > 1  # in several rows


def test_a_compiled_step_refuses_other_parameters():
    config = load_config(ROOT / "experiments" / "configs" / "paper_fig2.toml")
    law = law_params(config)
    compiled = CompiledStep(law)
    state = AgentState.initial(0, 3, 0.1, 0.2)
    assert compiled(state, 0.5, -0.5, [], law) == step(state, 0.5, -0.5, [], law)
    with pytest.raises(ValueError, match="other parameters"):
        compiled(state, 0.0, 0.0, [], law_params(load_config(
            ROOT / "experiments" / "configs" / "paper_fig3.toml")))  # fmt: skip


def test_a_robust_robot_stands_for_its_start_hold_while_its_law_runs():
    law = law_params(load_config(ROOT / "experiments" / "configs" / "paper_fig2.toml"))
    start = AgentState.initial(0, 3, 0.4, 0.4)
    held = Controller(start, law, Variant("robust", start_hold=3))
    free = Controller(start, law, Variant("robust", start_hold=0))
    paper = Controller(start, law, Variant("paper", start_hold=3))  # the paper's robot: none
    for k in range(5):
        got, want = held.sample(k * law.T, 0.0, 0.0), free.sample(k * law.T, 0.0, 0.0)
        assert got.state == want.state  # the law ran as if it moved
        assert (got.vx, got.vy) == ((0.0, 0.0) if k < 3 else (want.vx, want.vy))
        assert math.hypot(want.vx, want.vy) > 0.0
        moved = paper.sample(k * law.T, 0.0, 0.0)
        assert math.hypot(moved.vx, moved.vy) > 0.0
