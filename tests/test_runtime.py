"""What a robot makes of the world's setup reply (agents.runtime.parse_setup)."""

from dataclasses import fields
from pathlib import Path

import pytest

from zenform.agents.controller import CompiledStep, Controller, Variant
from zenform.agents.law import step
from zenform.agents.runtime import parse_setup
from zenform.agents.state import AgentState
from zenform.agents.wire import law_to_wire
from zenform.experiments.run.config import AgentConfig, load_config
from zenform.experiments.run.simulate import law_params
from zenform.transport import codec
from zenform.transport.codec import Rejected

ROOT = Path(__file__).resolve().parents[1]


def _reply(**extra: object) -> bytes:
    law = law_params(load_config(ROOT / "experiments" / "configs" / "paper_fig2.toml"))
    obj = {"id": 3, "mode": "async", "law": law_to_wire(law), "K": 2, "heading": 0.5, "phi": 0.1}
    return codec.encode_map({**obj, **extra})


def test_the_engine_is_the_reference_law_unless_the_world_says_fast():
    assert parse_setup(_reply(), 3).engine == "reference"  # a world that does not say
    setup = parse_setup(_reply(engine="fast"), 3)
    assert setup.engine == "fast"
    state = AgentState.initial(3, setup.K, setup.heading, setup.phi)
    assert isinstance(Controller(state, setup.law, compiled=True).law_step, CompiledStep)
    assert Controller(state, setup.law).law_step is step


@pytest.mark.parametrize("engine", ["numba", 1, None])
def test_an_unknown_engine_is_rejected(engine: object):
    with pytest.raises(Rejected) as info:
        parse_setup(_reply(engine=engine), 3)
    assert info.value.reason == "range"


def test_an_option_the_setup_leaves_out_takes_the_configs_default():
    setup = parse_setup(_reply(variant={"name": "robust"}), 3)
    config = AgentConfig()
    shared = [f.name for f in fields(Variant) if f.name != "name"]
    assert len(shared) >= 14  # every option of the robust robot is also a config key
    assert {k: getattr(setup.variant, k) for k in shared} == {
        k: getattr(config, k) for k in shared
    }
    assert setup.variant.pose_weight == 0.3 and setup.variant.link_margin == 1.0


def test_an_option_the_setup_gives_is_taken_and_checked():
    setup = parse_setup(_reply(variant={"name": "robust", "pose_weight": 0.5, "ttl": 7}), 3)
    assert (setup.variant.pose_weight, setup.variant.ttl, setup.variant.gain) == (0.5, 7, 1.0)
    with pytest.raises(Rejected):
        parse_setup(_reply(variant={"name": "robust", "pose_weight": 1.5}), 3)
    with pytest.raises(Rejected):
        parse_setup(_reply(variant={"name": "robust", "dedup": "yes"}), 3)
