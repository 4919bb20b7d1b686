"""What a robot makes of the world's setup reply (agents.runtime.parse_setup)."""

from pathlib import Path

import pytest

from zenform.agents.controller import CompiledStep, Controller
from zenform.agents.law import step
from zenform.agents.runtime import parse_setup
from zenform.agents.state import AgentState
from zenform.agents.wire import law_to_wire
from zenform.experiments.config import load_config
from zenform.experiments.simulate import law_params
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
