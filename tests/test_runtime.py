"""What a robot makes of the world's setup reply (agents.setup, one type both ends use)."""

from dataclasses import fields
from pathlib import Path
from typing import Any

import msgspec
import pytest

from zenform.agents.controller import CompiledStep, Controller, Variant
from zenform.agents.law import step
from zenform.agents.setup import LawStart, RectangleStart, Setup, encode_setup, read_setup
from zenform.agents.state import AgentState
from zenform.experiments.run.config import AgentConfig, load_config
from zenform.experiments.run.simulate import law_params
from zenform.transport import codec
from zenform.transport.codec import Rejected

ROOT = Path(__file__).resolve().parents[1]
LAW = law_params(load_config(ROOT / "experiments" / "configs" / "paper_fig2.toml"))


def _setup(**extra: Any) -> Setup:
    start = RectangleStart(LAW, K=2, heading=0.5, phi=0.1)
    return Setup(**{"id": 3, "mode": "async", "law": start, "variant": Variant(), **extra})


def _reply(**extra: Any) -> bytes:
    """A reply as a plain map, as any world would send it (`extra` replaces its keys)."""
    return codec.encode_map({**msgspec.to_builtins(_setup()), **extra})


def _reason(data: bytes) -> str:
    with pytest.raises(Rejected) as info:
        read_setup(data, 3)
    return info.value.reason


def test_the_world_s_setup_reads_back_as_itself():
    setup = _setup(engine="fast", phase=0.05, speed=4.0, wall0=12.5)
    assert read_setup(encode_setup(setup), 3) == setup
    other = LawStart("mylaws.meet:Rendezvous", {"radius": 0.5}, 20, 0.1, 1.0, 4.0, 1.5, -2.0, 0.3)
    told = read_setup(encode_setup(_setup(law=other)), 3)
    assert told == _setup(law=other)
    assert (told.T, told.vmax, told.n) == (0.1, 1.0, 20)
    assert told.law.start(3) == other.start(3)


def test_the_engine_is_the_reference_law_unless_the_world_says_fast():
    setup = read_setup(_reply(), 3)
    assert setup.engine == "reference"  # a world that does not say
    setup = read_setup(_reply(engine="fast"), 3)
    assert setup.engine == "fast"
    assert isinstance(setup.law, RectangleStart)
    state = AgentState.initial(3, setup.law.K, setup.law.heading, setup.law.phi)
    assert isinstance(Controller(state, setup.law.law, compiled=True).law_step, CompiledStep)
    assert Controller(state, setup.law.law).law_step is step


@pytest.mark.parametrize(("engine", "reason"), [("numba", "range"), (1, "type"), (None, "type")])
def test_an_unknown_engine_is_rejected(engine: object, reason: str):
    assert _reason(_reply(engine=engine)) == reason


def test_an_option_the_setup_leaves_out_takes_the_configs_default():
    setup = read_setup(_reply(variant={"name": "robust"}), 3)
    config = AgentConfig()
    shared = [f.name for f in fields(Variant) if f.name != "name"]
    assert len(shared) >= 14  # every option of the robust robot is also a config key
    assert {k: getattr(setup.variant, k) for k in shared} == {
        k: getattr(config, k) for k in shared
    }
    assert setup.variant.pose_weight == 0.3 and setup.variant.link_margin == 1.0


def test_an_option_the_setup_gives_is_taken_and_checked():
    setup = read_setup(_reply(variant={"name": "robust", "pose_weight": 0.5, "ttl": 7}), 3)
    assert (setup.variant.pose_weight, setup.variant.ttl, setup.variant.gain) == (0.5, 7, 1.0)
    assert _reason(_reply(variant={"name": "robust", "pose_weight": 1.5})) == "range"
    assert _reason(_reply(variant={"name": "robust", "gain": 0.0})) == "range"
    assert _reason(_reply(variant={"name": "robust", "ttl": 0})) == "range"
    assert _reason(_reply(variant={"name": "robust", "dedup": "yes"})) == "type"


def test_a_setup_without_its_variant_or_with_what_it_does_not_know_is_rejected():
    data = msgspec.to_builtins(_setup())
    del data["variant"]
    assert _reason(codec.encode_map(data)) == "type"  # not the paper's robot by default
    assert _reason(_reply(colour="blue")) == "type"
    assert _reason(_reply(mode="sometimes")) == "range"


def test_a_setup_out_of_range_is_rejected():
    law = msgspec.to_builtins(_setup())["law"]
    assert _reason(_reply(law={**law, "K": 0})) == "range"
    assert _reason(_reply(law={**law, "K": LAW.n + 1})) == "range"  # K_i(0) <= n
    assert _reason(_reply(law={**law, "law": {**law["law"], "T": 0.0}})) == "range"
    assert _reason(_reply(law={**law, "law": {**law["law"], "s1": float("nan")}})) == "range"
    assert _reason(_reply(law={**law, "law": {**law["law"], "gamma": "sideways"}})) == "range"
    assert _reason(_reply(law={**law, "type": "circle"})) == "type"
    assert _reason(_reply(phase=LAW.T)) == "range"  # phase in [0, T)
    assert _reason(_reply(clock={"rate": -1.0})) == "range"


def test_a_setup_for_another_robot_is_rejected():
    assert read_setup(_reply(), 3).id == 3
    assert _reason(_reply(id=4)) == "range"
