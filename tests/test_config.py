import math
import pickle
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zenform.experiments.errors import MISSING, ConfigError, ExperimentError
from zenform.experiments.run.config import (
    AgentConfig,
    BurstConfig,
    ClocksConfig,
    Config,
    FaultEvent,
    FaultsConfig,
    ParamsConfig,
    RunConfig,
    SwarmConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    config_to_toml,
    load_config,
    parse_override,
)
from zenform.experiments.run.laws import SPEC_EXPECTED

FULL = """
name = "paper-fig2"
seed = 7

[swarm]
n = 4
K0 = [2, 3]
K_init = [1, 2, 3, 4]
area = [20, 5.5]
positions = [[0, 0], [1.5, 0], [3, 1], [-2.25, 4]]
headings = [0.0, 1, 3.14, 0.5]

[params]
s1 = 1.5
s2 = 2
r = 5.0
T = 0.05
v0 = 0.3
vmax = 1.5

[run]
mode = "async"
duration = 120
stop_when_formed = false
speed = 4.0
metric_period = 0.5

[agent]
settle_steps = 20
settle_tol = 0.01
phi_tol = 1e-6
cross_tol = 0.25
variant = "paper"
ttl = 3
extrapolate = false
dedup = false
gain = 0.5
keep_count = false

[faults]
loss = 0.1
delay = 0.02
jitter = 0.005
delay_dist = "pareto"
duplicate = 0.05
reorder = 1
pose_noise = 0.01

[faults.burst]
p = 0.05
r = 0.4
h = 0.1
k = 0.99

[[faults.events]]
kind = "kill"
at = 10
robots = [3]
restart_after = 5.5

[[faults.events]]
kind = "pause"
at = 20.5
robots = [0, 2]
duration = 3

[[faults.events]]
kind = "partition"
at = 30.0
robots = [1, 2, 0]
duration = 90  # ends exactly at run.duration

[[faults.events]]
kind = "kill"
at = 100
robots = [1]

[clocks]
skew = 0.01
jitter = 0.1
phase = "random"
"""


def write(tmp_path: Path, text: str, name: str = "exp.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(tmp_path: Path, text: str, overrides: tuple[str, ...] = ()) -> ConfigError:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides)
    return info.value


def assert_one_line(error: ConfigError) -> None:
    message = str(error)
    assert message
    assert "\n" not in message and "\r" not in message


# ------------------------------------------------------------------------- defaults, values


def test_minimal_file_fills_in_every_default(tmp_path):
    path = write(tmp_path, "[swarm]\nn = 5\n", name="my-run.toml")
    config = load_config(path)
    assert config.name == "my-run"
    assert config.seed == 0
    assert config.source == str(path)
    assert config.swarm == SwarmConfig(
        n=5, K0=(1, 5), K_init=None, area=(10.0, 10.0), positions=None, headings=None
    )
    assert config.params == ParamsConfig(s1=1.0, s2=1.0, r=4.0, T=0.1, v0=0.2, vmax=2.0)
    assert config.run == RunConfig(
        mode="lockstep", duration=600.0, stop_when_formed=True, speed=1.0, metric_period=1.0
    )
    assert config.agent == AgentConfig(
        settle_steps=10,
        settle_tol=0.002,
        phi_tol=1e-4,
        cross_tol=0.1,
        variant="robust",
        ttl=20,
        extrapolate=True,
        dedup=True,
        gain=1.0,
        keep_count=True,
    )
    assert config.faults == FaultsConfig(
        loss=0.0,
        delay=0.0,
        jitter=0.0,
        delay_dist="uniform",
        duplicate=0.0,
        reorder=0.0,
        pose_noise=0.0,
        burst=None,
        events=(),
    )
    assert config.clocks == ClocksConfig(skew=0.0, jitter=0.0, phase="aligned")


def test_defaults_of_the_agent_variant_and_fault_keys(tmp_path):
    config = load_config(write(tmp_path, "[swarm]\nn = 3\n"))
    agent, faults = config.agent, config.faults
    assert (agent.variant, agent.ttl, agent.extrapolate, agent.dedup) == ("robust", 20, True, True)
    assert agent.gain == 1.0 and type(agent.gain) is float
    assert agent.keep_count is True and agent.pose_weight == 0.3
    assert (agent.keep_connected, agent.link_margin, agent.agreement) == (True, 1.0, "push")
    assert (agent.fold, agent.hold, agent.rejoin) == ("direct", 150, True)
    assert agent.relay_ahead is True
    assert faults.delay_dist == "uniform"
    assert faults.pose_noise == 0.0
    assert faults.burst is None
    assert faults.events == ()


def test_burst_defaults_follow_netem(tmp_path):
    text = '[swarm]\nn = 3\n[run]\nmode = "async"\n[faults.burst]\np = 0.25\n'
    assert load_config(write(tmp_path, text)).faults.burst == BurstConfig(
        p=0.25, r=0.75, h=0.0, k=1.0
    )
    text = '[swarm]\nn = 3\n[run]\nmode = "async"\n[faults]\nburst = {p = 0, h = 0.5}\n'
    burst = load_config(write(tmp_path, text)).faults.burst
    assert burst == BurstConfig(p=0.0, r=1.0, h=0.5, k=1.0)
    assert all(type(v) is float for v in (burst.p, burst.r, burst.h, burst.k))


def test_full_file_is_read_with_exact_values_and_types(tmp_path):
    config = load_config(write(tmp_path, FULL))
    assert config.name == "paper-fig2"
    assert config.seed == 7
    swarm = config.swarm
    assert swarm.n == 4
    assert swarm.K0 == (2, 3)
    assert swarm.K_init == (1, 2, 3, 4)
    assert swarm.area == (20.0, 5.5)
    assert swarm.positions == ((0.0, 0.0), (1.5, 0.0), (3.0, 1.0), (-2.25, 4.0))
    assert swarm.headings == (0.0, 1.0, 3.14, 0.5)
    # ints given where floats are expected become floats
    assert all(type(v) is float for v in swarm.area)
    assert all(type(v) is float for xy in swarm.positions for v in xy)
    assert all(type(v) is float for v in swarm.headings)
    assert type(config.params.s2) is float and config.params.s2 == 2.0
    assert type(config.run.duration) is float and config.run.duration == 120.0
    assert type(config.faults.reorder) is float and config.faults.reorder == 1.0
    assert config.params == ParamsConfig(s1=1.5, s2=2.0, r=5.0, T=0.05, v0=0.3, vmax=1.5)
    assert config.run == RunConfig(
        mode="async", duration=120.0, stop_when_formed=False, speed=4.0, metric_period=0.5
    )
    assert config.agent == AgentConfig(
        settle_steps=20,
        settle_tol=0.01,
        phi_tol=1e-6,
        cross_tol=0.25,
        variant="paper",
        ttl=3,
        extrapolate=False,
        dedup=False,
        gain=0.5,
        keep_count=False,
        anchor="first",  # the paper variant's readings of the text
        gamma="across",
    )
    assert config.faults == FaultsConfig(
        loss=0.1,
        delay=0.02,
        jitter=0.005,
        delay_dist="pareto",
        duplicate=0.05,
        reorder=1.0,
        pose_noise=0.01,
        burst=BurstConfig(p=0.05, r=0.4, h=0.1, k=0.99),
        events=(
            FaultEvent(kind="kill", at=10.0, robots=(3,), restart_after=5.5, duration=None),
            FaultEvent(kind="pause", at=20.5, robots=(0, 2), restart_after=None, duration=3.0),
            FaultEvent(kind="partition", at=30.0, robots=(1, 2, 0), duration=90.0),
            FaultEvent(kind="kill", at=100.0, robots=(1,)),
        ),
    )
    events = config.faults.events
    assert all(type(e.at) is float for e in events)
    assert type(events[1].duration) is float and type(events[0].restart_after) is float
    assert events[3].restart_after is None and events[3].duration is None
    assert config.clocks == ClocksConfig(skew=0.01, jitter=0.1, phase="random")


def test_config_is_frozen_and_hashable(tmp_path):
    config = load_config(write(tmp_path, FULL))
    with pytest.raises(AttributeError):
        config.seed = 3  # type: ignore[misc]
    with pytest.raises(AttributeError):
        config.swarm.n = 3  # type: ignore[misc]
    assert hash(config) == hash(load_config(write(tmp_path, FULL)))


def test_config_from_dict_accepts_tuples_and_defaults_name():
    config = config_from_dict({"swarm": {"n": 2, "K0": (1, 1), "positions": ((0, 0), (1, 0))}})
    assert config.source == "<config>"
    assert config.name == "config"
    assert config.swarm.K0 == (1, 1)
    assert config.swarm.positions == ((0.0, 0.0), (1.0, 0.0))
    assert config_from_dict({"swarm": {"n": 2}}, source="dir/sweep-a.toml").name == "sweep-a"


def test_dataclass_defaults_match_file_defaults():
    direct = Config(name="config", seed=0, swarm=SwarmConfig(n=3, K0=(1, 3)))
    assert direct == config_from_dict({"swarm": {"n": 3}})
    assert direct.source == "<config>"


def test_source_does_not_take_part_in_equality(tmp_path):
    a = load_config(write(tmp_path, FULL, name="a.toml"))
    b = load_config(write(tmp_path, FULL, name="b.toml"))
    assert a.source != b.source
    assert a == b


def test_headings_bounds():
    below_pi = math.nextafter(math.pi, 0.0)
    config = config_from_dict({"swarm": {"n": 2, "headings": [0.0, below_pi]}})
    assert config.swarm.headings == (0.0, below_pi)
    for bad in (math.pi, -0.1, 4.0):
        with pytest.raises(ConfigError) as info:
            config_from_dict({"swarm": {"n": 2, "headings": [0.0, bad]}})
        assert info.value.key == "swarm.headings"


def test_edge_values_of_ranges_are_accepted():
    config = config_from_dict(
        {
            "seed": 0,
            "swarm": {"n": 1, "K0": [1, 1], "K_init": [1]},
            "params": {"v0": 0.0},
            "run": {"mode": "async"},
            "agent": {"settle_steps": 1, "ttl": 1, "gain": 1},
            "faults": {
                "loss": 1.0,
                "duplicate": 0,
                "reorder": 0.0,
                "delay": 0,
                "pose_noise": 0,
                "burst": {"p": 1, "r": 0, "h": 1, "k": 0},
                "events": [
                    {"kind": "kill", "at": 0, "robots": [0], "restart_after": 600},
                    {"kind": "pause", "at": 599, "robots": [0], "duration": 1},
                ],
            },
            "clocks": {"skew": 0.999, "jitter": math.nextafter(0.5, 0.0)},
        }
    )
    assert config.faults.loss == 1.0
    assert config.faults.burst == BurstConfig(p=1.0, r=0.0, h=1.0, k=0.0)
    assert config.faults.events[0].restart_after == 600.0
    assert config.agent.gain == 1.0 and config.agent.ttl == 1
    assert config.params.v0 == 0.0
    assert config.swarm.K_init == (1,)


# ------------------------------------------------------------------------- output, round trip


def test_config_to_dict_is_complete_without_none(tmp_path):
    config = load_config(write(tmp_path, "[swarm]\nn = 3\n"))
    data = config_to_dict(config)
    assert set(data) == {"name", "seed", "swarm", "params", "run", "agent", "faults", "clocks"}
    assert set(data["swarm"]) == {"n", "K0", "area"}  # absent optionals are omitted
    assert data["swarm"]["K0"] == [1, 3]
    assert set(data["params"]) == {"s1", "s2", "r", "T", "v0", "vmax"}
    assert set(data["run"]) == {
        "mode", "duration", "stop_when_formed", "speed", "metric_period", "step_timeout",
        "start_timeout", "engine", "log", "log_budget", "log_every", "decisions_every",
        "agents_per_process",
    }  # fmt: skip
    assert set(data["agent"]) == {
        "settle_steps", "settle_tol", "phi_tol", "cross_tol", "variant", "ttl", "extrapolate",
        "dedup", "gain", "keep_count", "pose_weight", "anchor", "gamma", "row_change",
        "keep_connected", "link_margin", "agreement", "relay_ahead", "fold", "engine", "hold",
        "rejoin", "start_hold", "law",
    }  # fmt: skip
    assert set(data["faults"]) == {
        "loss", "delay", "jitter", "delay_dist", "duplicate", "reorder", "pose_noise", "events",
    }  # fmt: skip
    assert "burst" not in data["faults"]  # None: omitted
    assert data["faults"]["events"] == []
    assert set(data["clocks"]) == {"skew", "jitter", "phase"}

    def no_none(value):
        if isinstance(value, dict):
            return all(no_none(v) for v in value.values())
        if isinstance(value, list):
            return all(no_none(v) for v in value)
        return value is not None

    assert no_none(data)
    assert config_from_dict(data) == config


def test_config_to_dict_full_lists_are_lists(tmp_path):
    data = config_to_dict(load_config(write(tmp_path, FULL)))
    assert data["swarm"]["positions"] == [[0.0, 0.0], [1.5, 0.0], [3.0, 1.0], [-2.25, 4.0]]
    assert data["swarm"]["K_init"] == [1, 2, 3, 4]
    assert "source" not in data
    assert data["faults"]["burst"] == {"p": 0.05, "r": 0.4, "h": 0.1, "k": 0.99}
    assert data["faults"]["events"] == [
        {"kind": "kill", "at": 10.0, "robots": [3], "restart_after": 5.5},
        {"kind": "pause", "at": 20.5, "robots": [0, 2], "duration": 3.0},
        {"kind": "partition", "at": 30.0, "robots": [1, 2, 0], "duration": 90.0},
        {"kind": "kill", "at": 100.0, "robots": [1]},
    ]


def test_toml_round_trip_of_full_file(tmp_path):
    config = load_config(write(tmp_path, FULL))
    text = config_to_toml(config)
    again = load_config(write(tmp_path, text, name="resolved.toml"))
    assert again == config
    assert again.name == "paper-fig2"  # written explicitly, not taken from the new stem
    assert tomllib.loads(text) == config_to_dict(config)


def test_toml_writes_burst_and_events_as_tables_after_the_faults_keys(tmp_path):
    config = load_config(write(tmp_path, FULL))
    assert config.faults.burst is not None and len(config.faults.events) == 4
    text = config_to_toml(config)
    lines = text.splitlines()
    faults, burst, clocks = (lines.index(h) for h in ("[faults]", "[faults.burst]", "[clocks]"))
    events = [i for i, line in enumerate(lines) if line == "[[faults.events]]"]
    assert len(events) == 4
    assert faults < lines.index("pose_noise = 0.01") < burst < events[0] < clocks
    assert events[-1] < clocks
    assert "events = " not in text
    again = load_config(write(tmp_path, text, name="resolved.toml"))
    assert again.faults == config.faults
    assert again == config


def test_toml_round_trip_of_burst_and_three_events(tmp_path):
    config = config_from_dict(
        {
            "swarm": {"n": 3},
            "run": {"mode": "async", "duration": 50.0},
            "faults": {
                "burst": {"p": 0.1 + 0.2},
                "events": [
                    {"kind": "partition", "at": 1 / 3, "robots": [2], "duration": 10},
                    {"kind": "kill", "at": 5, "robots": [0, 1], "restart_after": 1e-3},
                    {"kind": "pause", "at": 0, "robots": [1], "duration": 50},
                ],
            },
        }
    )
    assert config.faults.burst == BurstConfig(p=0.1 + 0.2, r=1.0 - (0.1 + 0.2))
    text = config_to_toml(config)
    assert text.count("[[faults.events]]") == 3 and text.count("[faults.burst]") == 1
    again = load_config(write(tmp_path, text))
    assert again == config
    assert again.faults.events[0].at == 1 / 3
    assert tomllib.loads(text)["faults"]["events"][1] == {
        "kind": "kill",
        "at": 5.0,
        "robots": [0, 1],
        "restart_after": 1e-3,
    }


def test_toml_without_burst_or_events(tmp_path):
    config = load_config(write(tmp_path, "[swarm]\nn = 3\n"))
    text = config_to_toml(config)
    assert "[faults.burst]" not in text and "[[faults.events]]" not in text
    assert "events = []" in text
    assert load_config(write(tmp_path, text)) == config


def test_toml_round_trip_of_awkward_floats_and_strings(tmp_path):
    config = config_from_dict(
        {
            "name": 'we"ird\\ name\n\t\x01\x7f é ✓ 🚀',
            "seed": 2**62,
            "swarm": {"n": 2, "positions": [[0.1 + 0.2, -0.0], [1e-300, 5e-324]]},
            "params": {"T": 1e-4, "s1": 0.1 + 0.2, "r": 123456789.123456789, "v0": 1 / 3},
            "agent": {"phi_tol": 1e-4, "settle_tol": 2.5e-17},
        }
    )
    text = config_to_toml(config)
    again = load_config(write(tmp_path, text))
    assert again == config
    assert again.params.T == 1e-4
    assert again.swarm.positions == ((0.1 + 0.2, -0.0), (1e-300, 5e-324))
    assert math.copysign(1.0, again.swarm.positions[0][1]) == -1.0
    assert again.name == config.name


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
positive = st.floats(min_value=1e-300, max_value=1e300, allow_nan=False)
unit = st.floats(min_value=0.0, max_value=1.0)
unit_open = st.floats(min_value=0.0, max_value=1.0, exclude_max=True)
below_half = st.floats(min_value=0.0, max_value=0.5, exclude_max=True)


@st.composite
def fault_events(draw, n, duration):
    kind = draw(st.sampled_from(["kill", "pause", "partition"] if n > 1 else ["kill", "pause"]))
    most = n - 1 if kind == "partition" else n
    robots = draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=most, unique=True))
    # fractions that keep every end well inside the run, even after rounding
    event = {"kind": kind, "at": duration * draw(st.floats(0.0, 0.4)), "robots": robots}
    length = duration * draw(st.floats(0.01, 0.4))
    if kind != "kill":
        event["duration"] = length
    elif draw(st.booleans()):
        event["restart_after"] = length
    return event


@st.composite
def config_dicts(draw):
    n = draw(st.integers(min_value=1, max_value=6))
    lo = draw(st.integers(min_value=1, max_value=n))
    hi = draw(st.integers(min_value=lo, max_value=n))
    swarm = {"n": n, "K0": [lo, hi], "area": [draw(positive), draw(positive)]}
    if draw(st.booleans()):
        swarm["K_init"] = draw(st.lists(st.integers(1, n), min_size=n, max_size=n))
    if draw(st.booleans()):
        swarm["positions"] = draw(
            st.lists(st.lists(finite, min_size=2, max_size=2), min_size=n, max_size=n)
        )
    if draw(st.booleans()):
        swarm["headings"] = draw(
            st.lists(
                st.floats(min_value=0.0, max_value=math.pi, exclude_max=True),
                min_size=n,
                max_size=n,
            )
        )
    v0 = draw(st.floats(min_value=0.0, max_value=10.0))
    vmax = draw(st.floats(min_value=v0, max_value=20.0, exclude_min=True))
    mode = draw(st.sampled_from(["lockstep", "async"]))
    duration = draw(positive)
    faults = {"delay_dist": draw(st.sampled_from(["uniform", "normal", "pareto"]))}
    clocks = {}
    if mode == "async":  # lockstep runs keep the faults and clocks at their defaults
        faults |= {
            "loss": draw(unit),
            "delay": draw(st.floats(0.0, 1e6)),
            "reorder": draw(unit),
            "pose_noise": draw(st.floats(0.0, 1e3)),
            "events": draw(st.lists(fault_events(n, duration), max_size=4)),
        }
        if draw(st.booleans()):
            p = draw(st.floats(0.0, 1.0, exclude_min=True))
            faults["burst"] = {"p": p, "h": draw(unit), "k": draw(unit)}
            if draw(st.booleans()):
                faults["burst"]["r"] = draw(unit)
        clocks = {
            "skew": draw(unit_open),
            "jitter": draw(below_half),
            "phase": draw(st.sampled_from(["aligned", "random"])),
        }
    return {
        "name": draw(st.text(min_size=1, max_size=20)),
        "seed": draw(st.integers(min_value=0, max_value=2**63 - 1)),
        "swarm": swarm,
        "params": {
            "s1": (s1 := draw(positive)),
            "r": max(s1, 1.0) * draw(st.floats(min_value=1.001, max_value=100.0)),  # s2 = 1
            "T": draw(positive),
            "v0": v0,
            "vmax": vmax,
        },
        "run": {"mode": mode, "duration": duration, "stop_when_formed": draw(st.booleans())},
        "agent": {
            "settle_steps": draw(st.integers(min_value=1, max_value=10**6)),
            "phi_tol": draw(positive),
            "cross_tol": draw(
                st.floats(min_value=0.0, max_value=0.5, exclude_min=True, exclude_max=True)
            ),
            "variant": draw(st.sampled_from(["paper", "robust"])),
            "ttl": draw(st.integers(min_value=1, max_value=1000)),
            "dedup": draw(st.booleans()),
            "gain": draw(st.floats(min_value=0.0, max_value=1.0, exclude_min=True)),
            "keep_count": draw(st.booleans()),
            "pose_weight": draw(st.floats(min_value=0.0, max_value=1.0, exclude_min=True)),
            "keep_connected": draw(st.booleans()),
            "link_margin": draw(st.floats(min_value=0.0, max_value=10.0)),
            "agreement": draw(st.sampled_from(["average", "chain", "push"])),
            "fold": draw(st.sampled_from(["paper", "direct"])),
        },
        "faults": faults,
        "clocks": clocks,
    }


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=config_dicts())
def test_toml_round_trip_property(tmp_path, data):
    config = config_from_dict(data)
    path = write(tmp_path, config_to_toml(config))
    assert load_config(path) == config
    assert config_from_dict(config_to_dict(config)) == config


# ------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("text", "key"),
    [
        # unknown keys and sections
        ("[swarm]\nn = 3\nnn = 4\n", "swarm.nn"),
        ("bogus = 1\n[swarm]\nn = 3\n", "bogus"),
        ("[swarm]\nn = 3\n[swarmm]\nn = 3\n", "swarmm"),
        ("[swarm]\nn = 3\n[params]\nvmin = 0.1\n", "params.vmin"),
        ("[swarm]\nn = 3\n[faults]\nloss_rate = 0.1\n", "faults.loss_rate"),
        # wrong type
        ('[swarm]\nn = "3"\n', "swarm.n"),
        ("[swarm]\nn = 3.0\n", "swarm.n"),
        ("[swarm]\nn = true\n", "swarm.n"),
        ("seed = true\n[swarm]\nn = 3\n", "seed"),
        ("seed = 1.5\n[swarm]\nn = 3\n", "seed"),
        ('seed = "7"\n[swarm]\nn = 3\n', "seed"),
        ("name = 3\n[swarm]\nn = 3\n", "name"),
        ('name = ""\n[swarm]\nn = 3\n', "name"),
        ('[swarm]\nn = 3\n[params]\nT = "0.1"\n', "params.T"),
        ("[swarm]\nn = 3\n[faults]\nloss = true\n", "faults.loss"),
        ("[swarm]\nn = 3\n[agent]\nsettle_steps = 2.0\n", "agent.settle_steps"),
        ('[swarm]\nn = 3\n[run]\nstop_when_formed = "yes"\n', "run.stop_when_formed"),
        ("[swarm]\nn = 3\n[run]\nstop_when_formed = 1\n", "run.stop_when_formed"),
        ("[swarm]\nn = 3\nK0 = [1.0, 2]\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK0 = [true, 2]\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK_init = [1, 2.0, 3]\n", "swarm.K_init"),
        ("[swarm]\nn = 3\nK_init = 2\n", "swarm.K_init"),
        ('[swarm]\nn = 3\narea = "big"\n', "swarm.area"),
        # out of range
        ("[swarm]\nn = 0\n", "swarm.n"),
        ("[swarm]\nn = -2\n", "swarm.n"),
        ("seed = -1\n[swarm]\nn = 3\n", "seed"),
        ("[swarm]\nn = 3\n[faults]\nloss = 1.5\n", "faults.loss"),
        ("[swarm]\nn = 3\n[faults]\nloss = -0.1\n", "faults.loss"),
        ("[swarm]\nn = 3\n[faults]\ndelay = -0.5\n", "faults.delay"),
        ("[swarm]\nn = 3\n[faults]\njitter = -1\n", "faults.jitter"),
        ("[swarm]\nn = 3\n[faults]\nduplicate = 2\n", "faults.duplicate"),
        ("[swarm]\nn = 3\n[faults]\nreorder = -1\n", "faults.reorder"),
        ("[swarm]\nn = 3\n[params]\nT = 0\n", "params.T"),
        ("[swarm]\nn = 3\n[params]\ns1 = -1.0\n", "params.s1"),
        ("[swarm]\nn = 3\n[params]\nr = 0.0\n", "params.r"),
        ("[swarm]\nn = 3\n[params]\nv0 = -0.1\n", "params.v0"),
        ("[swarm]\nn = 3\n[run]\nduration = 0\n", "run.duration"),
        ("[swarm]\nn = 3\n[run]\nspeed = -1\n", "run.speed"),
        ("[swarm]\nn = 3\n[run]\nmetric_period = 0\n", "run.metric_period"),
        ("[swarm]\nn = 3\n[agent]\nsettle_steps = 0\n", "agent.settle_steps"),
        ("[swarm]\nn = 3\n[agent]\nsettle_tol = 0\n", "agent.settle_tol"),
        ("[swarm]\nn = 3\n[agent]\ncross_tol = 0.5\n", "agent.cross_tol"),
        ("[swarm]\nn = 3\n[agent]\ncross_tol = 0\n", "agent.cross_tol"),
        ("[swarm]\nn = 3\n[clocks]\nskew = 1.0\n", "clocks.skew"),
        ("[swarm]\nn = 3\n[clocks]\njitter = -0.1\n", "clocks.jitter"),
        ("[swarm]\nn = 3\nK0 = [3, 2]\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK0 = [1, 4]\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK0 = [0, 2]\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK0 = [1, 2, 3]\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK0 = 2\n", "swarm.K0"),
        ("[swarm]\nn = 3\nK_init = [1, 2]\n", "swarm.K_init"),
        ("[swarm]\nn = 3\nK_init = [1, 2, 3, 1]\n", "swarm.K_init"),
        ("[swarm]\nn = 3\nK_init = [1, 2, 4]\n", "swarm.K_init"),
        ("[swarm]\nn = 3\nK_init = [0, 2, 3]\n", "swarm.K_init"),
        ("[swarm]\nn = 3\narea = [10.0]\n", "swarm.area"),
        ("[swarm]\nn = 3\narea = [10.0, 0.0]\n", "swarm.area"),
        ("[swarm]\nn = 3\narea = [10.0, -1.0]\n", "swarm.area"),
        # positions of the wrong shape
        ("[swarm]\nn = 3\npositions = [[0, 0], [1, 0]]\n", "swarm.positions"),
        ("[swarm]\nn = 2\npositions = [[0, 0], [1]]\n", "swarm.positions"),
        ("[swarm]\nn = 2\npositions = [[0, 0], [1, 0, 0]]\n", "swarm.positions"),
        ("[swarm]\nn = 2\npositions = [0, 1]\n", "swarm.positions"),
        ('[swarm]\nn = 2\npositions = [[0, 0], [1, "x"]]\n', "swarm.positions"),
        ("[swarm]\nn = 2\npositions = [[0, 0], [1, true]]\n", "swarm.positions"),
        ("[swarm]\nn = 2\nheadings = [0.0]\n", "swarm.headings"),
        # NaN and infinity
        ("[swarm]\nn = 3\n[faults]\nloss = nan\n", "faults.loss"),
        ("[swarm]\nn = 3\n[faults]\ndelay = inf\n", "faults.delay"),
        ("[swarm]\nn = 3\n[params]\nT = nan\n", "params.T"),
        ("[swarm]\nn = 3\n[params]\nvmax = inf\n", "params.vmax"),
        ("[swarm]\nn = 3\n[run]\nduration = +inf\n", "run.duration"),
        ("[swarm]\nn = 3\narea = [nan, 1.0]\n", "swarm.area"),
        ("[swarm]\nn = 2\npositions = [[0, 0], [nan, 1]]\n", "swarm.positions"),
        ("[swarm]\nn = 2\npositions = [[0, 0], [1, -inf]]\n", "swarm.positions"),
        ("[swarm]\nn = 2\nheadings = [0.0, nan]\n", "swarm.headings"),
        ("[swarm]\nn = 3\ndensity = 0.0\n", "swarm.density"),
        ("[swarm]\nn = 3\narea = [2.0, 2.0]\ndensity = 0.5\n", "swarm.density"),
        # v0 must be below vmax
        ("[swarm]\nn = 3\n[params]\nv0 = 2.0\nvmax = 2.0\n", "params.vmax"),
        ("[swarm]\nn = 3\n[params]\nv0 = 3.0\n", "params.vmax"),
        # bad choices
        ('[swarm]\nn = 3\n[run]\nmode = "sync"\n', "run.mode"),
        ("[swarm]\nn = 3\n[run]\nmode = 1\n", "run.mode"),
        ('[swarm]\nn = 3\n[run]\nengine = "turbo"\n', "run.engine"),
        ('[swarm]\nn = 3\n[agent]\nanchor = "last"\n', "agent.anchor"),
        ('[swarm]\nn = 3\n[agent]\ngamma = "diagonal"\n', "agent.gamma"),
        ('[swarm]\nn = 3\n[agent]\nrow_change = "upstream"\n', "agent.row_change"),
        ('[swarm]\nn = 3\n[clocks]\nphase = "Random"\n', "clocks.phase"),
        # sections that are not tables
        ("swarm = 3\n", "swarm"),
        ("params = [1, 2]\n[swarm]\nn = 3\n", "params"),
        ('clocks = "aligned"\n[swarm]\nn = 3\n', "clocks"),
    ],
)
def test_invalid_config_names_file_and_key(tmp_path, text, key):
    error = load_error(tmp_path, text)
    path = str(tmp_path / "exp.toml")
    assert isinstance(error, ExperimentError)
    assert error.file == path
    assert error.key == key
    assert error.expected
    assert str(error).startswith(f"{path}: {key}: ")
    assert "expected " in str(error)
    assert_one_line(error)


ASYNC = '[swarm]\nn = 3\n[run]\nmode = "async"\nduration = 100\n'
EVENT = ASYNC + "[[faults.events]]\n"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        # [agent]
        ("[swarm]\nn = 3\n[agent]\ngain = 0\n", "agent.gain"),
        ("[swarm]\nn = 3\n[agent]\ngain = 1.5\n", "agent.gain"),
        ("[swarm]\nn = 3\n[agent]\ngain = -0.5\n", "agent.gain"),
        ("[swarm]\nn = 3\n[agent]\nttl = 0\n", "agent.ttl"),
        ("[swarm]\nn = 3\n[agent]\nkeep_count = 1\n", "agent.keep_count"),
        ("[swarm]\nn = 3\n[agent]\npose_weight = 0\n", "agent.pose_weight"),
        ("[swarm]\nn = 3\n[agent]\nttl = 2.0\n", "agent.ttl"),
        ('[swarm]\nn = 3\n[agent]\nvariant = "Paper"\n', "agent.variant"),
        ('[swarm]\nn = 3\n[agent]\nextrapolate = "yes"\n', "agent.extrapolate"),
        ("[swarm]\nn = 3\n[agent]\ndedup = 0\n", "agent.dedup"),
        ("[swarm]\nn = 3\n[agent]\nkeep_connected = 1\n", "agent.keep_connected"),
        ("[swarm]\nn = 3\n[agent]\nlink_margin = -0.5\n", "agent.link_margin"),
        ('[swarm]\nn = 3\n[agent]\nagreement = "fast"\n', "agent.agreement"),
        ('[swarm]\nn = 3\n[agent]\nfold = "straight"\n', "agent.fold"),
        # [faults] scalars, in an async run
        (ASYNC + "[faults]\nloss = 1.01\n", "faults.loss"),
        (ASYNC + "[faults]\ndelay = -0.01\n", "faults.delay"),
        (ASYNC + '[faults]\ndelay_dist = "lognormal"\n', "faults.delay_dist"),
        (ASYNC + "[faults]\npose_noise = -0.1\n", "faults.pose_noise"),
        (ASYNC + "[faults]\npose_noise = inf\n", "faults.pose_noise"),
        # [faults.burst]
        (ASYNC + "[faults.burst]\np = 0\nr = 0\n", "faults.burst.r"),
        (ASYNC + "[faults.burst]\np = 1.5\n", "faults.burst.p"),
        (ASYNC + "[faults.burst]\np = -0.1\n", "faults.burst.p"),
        (ASYNC + "[faults.burst]\nr = 0.5\n", "faults.burst.p"),
        (ASYNC + "[faults.burst]\np = 0.1\nr = 1.1\n", "faults.burst.r"),
        (ASYNC + "[faults.burst]\np = 0.1\nh = 2\n", "faults.burst.h"),
        (ASYNC + "[faults.burst]\np = 0.1\nk = -1\n", "faults.burst.k"),
        (ASYNC + "[faults.burst]\np = 0.1\nq = 0.5\n", "faults.burst.q"),
        (ASYNC + "[faults]\nburst = 0.1\n", "faults.burst"),
        # [[faults.events]]
        (ASYNC + "[faults]\nevents = 3\n", "faults.events"),
        (ASYNC + "[faults]\nevents = [1, 2]\n", "faults.events"),
        (ASYNC + '[faults]\nevents = "kill"\n', "faults.events"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [3]\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [-1]\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [0, 1, 0]\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = []\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = 1\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [1.0]\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [true]\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\n', "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [0]\nduration = 5\n',
         "faults.events[0].duration"),
        (EVENT + 'kind = "pause"\nat = 1\nrobots = [0]\n', "faults.events[0].duration"),
        (EVENT + 'kind = "pause"\nat = 1\nrobots = [0]\nduration = 0\n',
         "faults.events[0].duration"),
        (EVENT + 'kind = "partition"\nat = 1\nrobots = [0]\n', "faults.events[0].duration"),
        (EVENT + 'kind = "partition"\nat = 1\nrobots = [2, 0, 1]\nduration = 5\n',
         "faults.events[0].robots"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [0]\n'
         '[[faults.events]]\nkind = "pause"\nat = 90\nrobots = [1]\nduration = 10.5\n',
         "faults.events[1].duration"),
        (EVENT + 'kind = "partition"\nat = 60\nrobots = [1]\nduration = 41\n',
         "faults.events[0].duration"),
        (EVENT + 'kind = "kill"\nat = 90\nrobots = [1]\nrestart_after = 10.001\n',
         "faults.events[0].restart_after"),
        (EVENT + 'kind = "kill"\nat = 9\nrobots = [1]\nrestart_after = 0\n',
         "faults.events[0].restart_after"),
        (EVENT + 'kind = "pause"\nat = 9\nrobots = [1]\nduration = 1\nrestart_after = 1\n',
         "faults.events[0].restart_after"),
        (EVENT + 'kind = "kill"\nat = 1\nrobots = [0]\nwhen = 3\n', "faults.events[0].when"),
        (EVENT + 'kind = "crash"\nat = 1\nrobots = [0]\n', "faults.events[0].kind"),
        (EVENT + "at = 1\nrobots = [0]\n", "faults.events[0].kind"),
        (EVENT + 'kind = "kill"\nrobots = [0]\n', "faults.events[0].at"),
        (EVENT + 'kind = "kill"\nat = -1\nrobots = [0]\n', "faults.events[0].at"),
        (EVENT + 'kind = "kill"\nat = 100\nrobots = [0]\n', "faults.events[0].at"),
        (EVENT + 'kind = "kill"\nat = "1"\nrobots = [0]\n', "faults.events[0].at"),
        # [clocks]
        (ASYNC + "[clocks]\njitter = 0.5\n", "clocks.jitter"),
        (ASYNC + "[clocks]\njitter = 0.75\n", "clocks.jitter"),
        (ASYNC + "[clocks]\nskew = 1\n", "clocks.skew"),
    ],
)  # fmt: skip
def test_invalid_agent_fault_and_clock_keys_are_named(tmp_path, text, key):
    error = load_error(tmp_path, text)
    path = str(tmp_path / "exp.toml")
    assert error.file == path
    assert error.key == key
    assert error.expected
    assert str(error).startswith(f"{path}: {key}: ")
    assert_one_line(error)


def test_burst_that_never_moves_says_why(tmp_path):
    error = load_error(tmp_path, ASYNC + "[faults.burst]\np = 0.0\nr = 0.0\n")
    assert error.key == "faults.burst.r"
    assert error.reason == "p + r must be > 0 (the chain would never move)"
    assert error.got == 0.0


def test_event_errors_say_what_is_wrong(tmp_path):
    error = load_error(tmp_path, EVENT + 'kind = "kill"\nat = 1\nrobots = [0, 2, 2]\n')
    assert "robot 2 is listed twice" in str(error)
    assert error.got == [0, 2, 2]
    error = load_error(tmp_path, EVENT + 'kind = "pause"\nat = 1\nrobots = [0]\n')
    assert error.got is MISSING
    error = load_error(tmp_path, EVENT + 'kind = "pause"\nat = 95\nrobots = [0]\nduration = 6\n')
    assert "run.duration = 100.0" in error.expected
    assert error.got == 6.0
    error = load_error(tmp_path, EVENT + 'kind = "kill"\nat = 1\nrobots = [0]\nwhen = 3\n')
    assert error.reason == "unknown key"
    for valid in ("kind", "at", "robots", "restart_after", "duration"):
        assert valid in error.expected


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[faults]\nloss = 0.1\n", "faults.loss"),
        ("[faults]\ndelay = 0.01\n", "faults.delay"),
        ("[faults]\njitter = 0.01\n", "faults.jitter"),
        ("[faults]\nduplicate = 0.01\n", "faults.duplicate"),
        ("[faults]\nreorder = 0.01\n", "faults.reorder"),
        ("[faults]\npose_noise = 0.01\n", "faults.pose_noise"),
        ("[faults.burst]\np = 0.0\n", "faults.burst"),  # even a burst that never drops
        ('[[faults.events]]\nkind = "kill"\nat = 1\nrobots = [0]\n', "faults.events"),
        ("[clocks]\nskew = 0.01\n", "clocks.skew"),
        ("[clocks]\njitter = 0.01\n", "clocks.jitter"),
        ('[clocks]\nphase = "random"\n', "clocks.phase"),
        # the first key found, in that order
        ("[faults]\nreorder = 0.1\ndelay = 0.1\n[clocks]\nskew = 0.1\n", "faults.delay"),
        ('[clocks]\nphase = "random"\njitter = 0.1\n', "clocks.jitter"),
    ],
)
def test_lockstep_refuses_faults_and_clocks(tmp_path, text, key):
    for run in ("", '[run]\nmode = "lockstep"\n'):
        error = load_error(tmp_path, "[swarm]\nn = 3\n" + run + text)
        assert error.file == str(tmp_path / "exp.toml")
        assert error.key == key
        assert 'run.mode = "async"' in error.expected
        assert "its default" in error.expected
        assert_one_line(error)


def test_lockstep_error_carries_the_value_as_written(tmp_path):
    error = load_error(tmp_path, "[swarm]\nn = 3\n[faults]\nloss = 0.1\n")
    assert error.got == 0.1
    assert error.expected == 'its default, 0.0 (faults and clocks need run.mode = "async")'
    error = load_error(tmp_path, '[swarm]\nn = 3\n[clocks]\nphase = "random"\n')
    assert error.got == "random"
    assert '"aligned"' in error.expected


def test_lockstep_accepts_defaults_written_out_agent_keys_and_delay_dist(tmp_path):
    text = (
        '[swarm]\nn = 3\n[run]\nmode = "lockstep"\n'
        '[agent]\nvariant = "paper"\nttl = 2\ngain = 0.5\ndedup = false\n'
        '[faults]\nloss = 0\ndelay = 0.0\ndelay_dist = "normal"\nevents = []\n'
        '[clocks]\nskew = 0\nphase = "aligned"\n'
    )
    config = load_config(write(tmp_path, text))
    assert config.agent.variant == "paper" and config.agent.gain == 0.5
    assert config.faults == FaultsConfig(delay_dist="normal")
    assert config.clocks == ClocksConfig()


def test_async_accepts_faults_and_clocks(tmp_path):
    text = (
        ASYNC + "[faults]\nloss = 0.1\npose_noise = 0.05\n[faults.burst]\np = 0.01\n"
        '[[faults.events]]\nkind = "pause"\nat = 5\nrobots = [1, 2]\nduration = 2.5\n'
        '[clocks]\nskew = 0.02\njitter = 0.49\nphase = "random"\n'
    )
    config = load_config(write(tmp_path, text))
    assert config.faults.loss == 0.1 and config.faults.pose_noise == 0.05
    assert config.faults.burst == BurstConfig(p=0.01, r=0.99)
    assert config.faults.events == (FaultEvent(kind="pause", at=5.0, robots=(1, 2), duration=2.5),)
    assert config.clocks == ClocksConfig(skew=0.02, jitter=0.49, phase="random")


def test_missing_n_says_missing(tmp_path):
    for text in ("seed = 1\n", "[swarm]\nK0 = [1, 1]\n", "[params]\nT = 0.2\n"):
        error = load_error(tmp_path, text)
        assert error.key == "swarm.n"
        assert error.got is MISSING
        assert str(error) == f"{tmp_path / 'exp.toml'}: swarm.n: expected int >= 1, got <missing>"


def test_unknown_key_message_lists_valid_keys(tmp_path):
    error = load_error(tmp_path, "[swarm]\nn = 3\nnn = 4\n")
    message = str(error)
    assert "unknown key" in message
    for valid in ("n", "K0", "K_init", "area", "positions", "headings"):
        assert valid in error.expected
    assert error.got == 4
    assert_one_line(error)

    error = load_error(tmp_path, "[swarm]\nn = 3\n[swarmm]\nn = 3\n")
    assert "unknown section" in str(error)
    for valid in ("name", "seed", "swarm", "params", "run", "agent", "faults", "clocks"):
        assert valid in error.expected


def test_wrong_type_error_carries_value(tmp_path):
    error = load_error(tmp_path, "[swarm]\nn = 3.0\n")
    assert error.got == 3.0
    assert error.expected == "int >= 1"
    assert str(error) == f"{tmp_path / 'exp.toml'}: swarm.n: expected int >= 1, got 3.0"


def test_v0_vmax_error_says_greater_than_v0(tmp_path):
    error = load_error(tmp_path, "[swarm]\nn = 3\n[params]\nv0 = 2.5\nvmax = 1.0\n")
    assert error.key == "params.vmax"
    assert "greater than params.v0" in error.expected
    assert error.got == 1.0


def test_length_errors_say_how_many_items(tmp_path):
    error = load_error(tmp_path, "[swarm]\nn = 3\nK_init = [1, 2]\n")
    assert error.got == [1, 2]
    assert "2 items" in str(error)
    assert "3 ints" in str(error)
    error = load_error(tmp_path, "[swarm]\nn = 2\npositions = [[0, 0], [1]]\n")
    assert "[1]" in str(error)


def test_long_values_are_shortened_in_the_message(tmp_path):
    positions = ", ".join(f"[{i}.5, {i}.25]" for i in range(200))
    error = load_error(tmp_path, f"[swarm]\nn = 3\npositions = [{positions}]\n")
    assert len(error.got) == 200
    assert len(str(error)) < 600
    assert str(error).endswith("...")
    assert_one_line(error)


def test_config_from_dict_errors_name_source():
    with pytest.raises(ConfigError) as info:
        config_from_dict({"swarm": {"n": 0}}, source="inline")
    assert info.value.file == "inline"
    assert str(info.value).startswith("inline: swarm.n: ")
    with pytest.raises(ConfigError) as info:
        config_from_dict({"swarm": {"n": 2, "area": [10**400, 1]}})
    assert info.value.key == "swarm.area"
    with pytest.raises(ConfigError):
        config_from_dict([1, 2])  # type: ignore[arg-type]


def test_missing_file_is_config_error(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(ConfigError) as info:
        load_config(path)
    error = info.value
    assert error.file == str(path)
    assert error.key == "<file>"
    assert isinstance(error.got, FileNotFoundError)
    assert "No such file" in str(error)
    assert_one_line(error)


def test_toml_syntax_error_is_config_error_with_tomllib_message(tmp_path):
    text = "[swarm]\nn = = 3\n"
    with pytest.raises(tomllib.TOMLDecodeError) as toml_info:
        tomllib.loads(text)
    error = load_error(tmp_path, text)
    assert error.file == str(tmp_path / "exp.toml")
    assert error.key == "<file>"
    assert str(toml_info.value) in str(error)
    assert_one_line(error)


def test_non_utf8_file_is_config_error(tmp_path):
    path = tmp_path / "exp.toml"
    path.write_bytes(b'name = "\xff"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == "<file>"


# ------------------------------------------------------------------------- the error class


def test_config_error_format_and_attributes():
    error = ConfigError("a.toml", "swarm.n", "int >= 1", 0)
    assert (error.file, error.key, error.expected, error.got) == (
        "a.toml",
        "swarm.n",
        "int >= 1",
        0,
    )
    assert str(error) == "a.toml: swarm.n: expected int >= 1, got 0"
    assert str(ConfigError("a.toml", "run.mode", "x", "sync")) == (
        "a.toml: run.mode: expected x, got 'sync'"
    )
    assert str(ConfigError("a.toml", "swarm.n", "int >= 1", MISSING)) == (
        "a.toml: swarm.n: expected int >= 1, got <missing>"
    )
    assert str(ConfigError("f", "k", "multi\nline", "v\n", reason="r")) == (
        "f: k: r; expected multi line, got 'v\\n'"
    )
    assert isinstance(error, ExperimentError)
    assert issubclass(ExperimentError, Exception)


def test_config_error_pickles():
    error = ConfigError("a.toml", "swarm.nn", "one of (n)", 3, reason="unknown key")
    again = pickle.loads(pickle.dumps(error))
    assert isinstance(again, ConfigError)
    assert str(again) == str(error)
    assert (again.key, again.got, again.reason) == ("swarm.nn", 3, "unknown key")
    assert pickle.loads(pickle.dumps(ConfigError("f", "k", "e", MISSING))).got is MISSING


# ------------------------------------------------------------------------- overrides


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("seed=3", ("seed", 3)),
        ("swarm.K0=[4,4]", ("swarm.K0", [4, 4])),
        ("swarm.K0=[4, 4]", ("swarm.K0", [4, 4])),
        ("clocks.phase=random", ("clocks.phase", "random")),
        ('clocks.phase="random"', ("clocks.phase", "random")),
        ("run.stop_when_formed=false", ("run.stop_when_formed", False)),
        ("params.T=1e-4", ("params.T", 1e-4)),
        ("faults.loss=0.5", ("faults.loss", 0.5)),
        (" seed = 3 ", ("seed", 3)),
        ("name=my run", ("name", "my run")),
        ("name=a=b", ("name", "a=b")),
        ("name=", ("name", "")),
        ("swarm.positions=[[0, 0], [1.5, 2]]", ("swarm.positions", [[0, 0], [1.5, 2]])),
        ("faults.burst.p=0.2", ("faults.burst.p", 0.2)),
        (
            'faults.events=[{kind = "kill", at = 1, robots = [0]}]',
            ("faults.events", [{"kind": "kill", "at": 1, "robots": [0]}]),
        ),
        ("seed=3\nx = 4", ("seed", "3\nx = 4")),
    ],
)
def test_parse_override(text, expected):
    assert parse_override(text) == expected


@pytest.mark.parametrize("text", ["seed", "swarm.n", "", "=3", " = 3"])
def test_malformed_override_is_config_error(text):
    with pytest.raises(ConfigError) as info:
        parse_override(text)
    assert info.value.file == "--set"
    assert info.value.got == text
    assert str(info.value).startswith("--set: ")
    assert_one_line(info.value)


def test_overrides_are_applied(tmp_path):
    path = write(tmp_path, "seed = 1\n[swarm]\nn = 5\nK0 = [1, 2]\n")
    config = load_config(
        path,
        [
            "seed=3",
            "swarm.K0=[4,4]",
            "run.mode=async",
            "clocks.phase=random",
            "run.stop_when_formed=false",
            "faults.loss=0.25",
            "name=override-name",
        ],
    )
    assert config.seed == 3
    assert config.swarm.K0 == (4, 4)
    assert config.clocks.phase == "random"
    assert config.run.stop_when_formed is False
    assert config.faults.loss == 0.25
    assert config.name == "override-name"
    assert config.source == str(path)


def test_override_into_burst_sub_table(tmp_path):
    path = write(tmp_path, ASYNC)
    assert load_config(path, ["faults.burst.p=0.2"]).faults.burst == BurstConfig(p=0.2, r=0.8)
    config = load_config(path, ["faults.burst.p=0.2", "faults.burst.r=0.5", "faults.burst.k=0.9"])
    assert config.faults.burst == BurstConfig(p=0.2, r=0.5, h=0.0, k=0.9)
    path = write(tmp_path, ASYNC + "[faults.burst]\np = 0.1\nh = 0.3\n")
    config = load_config(path, ["faults.burst.p=0.2"])
    assert config.faults.burst == BurstConfig(p=0.2, r=0.8, h=0.3, k=1.0)
    assert load_config(path, ["faults.burst={p = 0.4}"]).faults.burst == BurstConfig(p=0.4, r=0.6)


def test_override_of_burst_is_validated_and_needs_async(tmp_path):
    path = write(tmp_path, ASYNC)
    with pytest.raises(ConfigError) as info:
        load_config(path, ["faults.burst.p=1.2"])
    assert (info.value.file, info.value.key) == (str(path), "faults.burst.p")
    with pytest.raises(ConfigError) as info:
        load_config(path, ["faults.burst.r=0.5"])
    assert info.value.key == "faults.burst.p" and info.value.got is MISSING
    with pytest.raises(ConfigError) as info:
        load_config(path, ["run.mode=lockstep", "faults.burst.p=0.2"])
    assert info.value.key == "faults.burst"


def test_override_of_events_replaces_the_array(tmp_path):
    path = write(tmp_path, EVENT + 'kind = "kill"\nat = 1\nrobots = [0]\n')
    assert len(load_config(path).faults.events) == 1
    config = load_config(
        path,
        ['faults.events=[{kind = "pause", at = 2, robots = [1], duration = 3},'
         ' {kind = "kill", at = 4, robots = [2], restart_after = 1}]'],
    )  # fmt: skip
    assert config.faults.events == (
        FaultEvent(kind="pause", at=2.0, robots=(1,), duration=3.0),
        FaultEvent(kind="kill", at=4.0, robots=(2,), restart_after=1.0),
    )
    assert load_config(path, ["faults.events=[]"]).faults.events == ()
    with pytest.raises(ConfigError) as info:
        load_config(path, ['faults.events=[{kind = "kill", at = 1, robots = [7]}]'])
    assert (info.value.file, info.value.key) == (str(path), "faults.events[0].robots")
    with pytest.raises(ConfigError) as info:
        load_config(path, ["faults.events=kill"])  # not TOML: a bare string
    assert info.value.key == "faults.events"


def test_unknown_burst_override_lists_burst_keys(tmp_path):
    path = write(tmp_path, ASYNC)
    with pytest.raises(ConfigError) as info:
        load_config(path, ["faults.burst.q=0.1"])
    assert info.value.file == "--set"
    assert "unknown key" in str(info.value)
    assert info.value.expected == "a key of [faults.burst]: one of (p, r, h, k)"


def test_apply_overrides_creates_the_sub_table():
    data = {"faults": {"loss": 0.1}}
    assert apply_overrides(data, ["faults.burst.p=0.2"], "a.toml") == {
        "faults": {"loss": 0.1, "burst": {"p": 0.2}}
    }
    assert apply_overrides({}, ["faults.burst.h=0.5"], "a.toml") == {
        "faults": {"burst": {"h": 0.5}}
    }
    assert data == {"faults": {"loss": 0.1}}
    with pytest.raises(ConfigError) as info:
        apply_overrides({"faults": {"burst": 3}}, ["faults.burst.p=0.2"], "a.toml")
    assert (info.value.file, info.value.key) == ("a.toml", "faults.burst")
    with pytest.raises(ConfigError) as info:
        apply_overrides({"faults": 3}, ["faults.burst.p=0.2"], "a.toml")
    assert (info.value.file, info.value.key) == ("a.toml", "faults")


def test_later_override_wins(tmp_path):
    path = write(tmp_path, "[swarm]\nn = 5\n")
    assert load_config(path, ["seed=3", "seed=4"]).seed == 4


def test_override_can_supply_required_key(tmp_path):
    path = write(tmp_path, "seed = 1\n")
    assert load_config(path, ["swarm.n=6"]).swarm.K0 == (1, 6)


@pytest.mark.parametrize(
    "override",
    [
        "swarm.nn=3",
        "bogus=1",
        "swarmm.n=3",
        "seed.x=1",
        "swarm.n.x=1",
        "swarm=3",
        "source=x",
        "faults.burst.q=0.1",
        "faults.bursts.p=0.1",
        "faults.events.0.at=1",
        "faults.loss.p=1",
        "faults.burst.p.x=1",
        "clocks.burst.p=0.1",
    ],
)
def test_unknown_override_key_names_set(tmp_path, override):
    path = write(tmp_path, "[swarm]\nn = 5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, [override])
    error = info.value
    assert error.file == "--set"
    assert error.key == override.partition("=")[0]
    assert str(error).startswith(f"--set: {error.key}: ")
    assert_one_line(error)


def test_unknown_override_lists_section_keys(tmp_path):
    path = write(tmp_path, "[swarm]\nn = 5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, ["faults.los=0.1"])
    assert "unknown key" in str(info.value)
    for key in ("loss", "delay", "jitter", "duplicate", "reorder"):
        assert key in info.value.expected


def test_malformed_override_in_load_config(tmp_path):
    path = write(tmp_path, "[swarm]\nn = 5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, ["seed3"])
    assert info.value.file == "--set"


def test_invalid_override_value_names_config_file(tmp_path):
    path = write(tmp_path, "[swarm]\nn = 5\n")
    for override, key in [
        ("swarm.K0=[4,6]", "swarm.K0"),
        ("faults.loss=2", "faults.loss"),
        ("clocks.phase=sometimes", "clocks.phase"),
        ("swarm.n=0", "swarm.n"),
        ("seed=three", "seed"),
        ("params.T=nan", "params.T"),
    ]:
        with pytest.raises(ConfigError) as info:
            load_config(path, [override])
        assert info.value.file == str(path)
        assert info.value.key == key


def test_apply_overrides_returns_new_dict():
    data = {"seed": 1, "swarm": {"n": 5, "K0": [1, 2]}}
    result = apply_overrides(data, ["seed=2", "swarm.K0=[3,3]", "clocks.skew=0.1"], "a.toml")
    assert result == {"seed": 2, "swarm": {"n": 5, "K0": [3, 3]}, "clocks": {"skew": 0.1}}
    assert data == {"seed": 1, "swarm": {"n": 5, "K0": [1, 2]}}
    assert apply_overrides(data, [], "a.toml") == data
    assert apply_overrides(data, [], "a.toml") is not data


def test_override_into_non_table_section_names_file():
    with pytest.raises(ConfigError) as info:
        apply_overrides({"swarm": 3}, ["swarm.n=4"], "a.toml")
    assert (info.value.file, info.value.key) == ("a.toml", "swarm")


def test_every_error_message_is_one_line(tmp_path):
    texts = [
        "[swarm]\nn = 3\nnn = 4\n",
        "[swarm\n",
        '[swarm]\nn = 3\n[run]\nmode = "a\\nb"\n',
        "[swarm]\nn = 3\nK_init = [1, 2]\n",
        "",
    ]
    for text in texts:
        assert_one_line(load_error(tmp_path, text))
    assert_one_line(load_error(tmp_path, "[swarm]\nn = 3\n", ("bogus=1\n2",)))


def test_r_must_exceed_both_spacings(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text("[swarm]\nn = 3\n[params]\ns1 = 1.0\ns2 = 2.0\nr = 1.5\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == "params.r"
    assert str(path) in str(info.value)


@pytest.mark.parametrize("key", ["step_timeout", "start_timeout"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_run_timings_must_be_positive(key, value):
    with pytest.raises(ConfigError, match=f"run.{key}"):
        config_from_dict({"swarm": {"n": 3}, "run": {key: value}})


@pytest.mark.parametrize(
    ("agent", "expected"),
    [
        ('variant = "paper"', ("first", "across", "downstream")),
        ('variant = "robust"', ("newest", "along", "downstream")),
        ("", ("newest", "along", "downstream")),
        ('variant = "paper"\nanchor = "newest"\nrow_change = "both"', ("newest", "across", "both")),
    ],
)
def test_each_variant_has_its_readings_and_a_key_given_wins(tmp_path, agent, expected):
    config = load_config(write(tmp_path, f"[swarm]\nn = 3\n[agent]\n{agent}\n"))
    a = config.agent
    assert (a.anchor, a.gamma, a.row_change) == expected
    assert config_from_dict(config_to_dict(config)) == config


def test_density_makes_the_square_of_n_robots_and_follows_swarm_n(tmp_path):
    path = tmp_path / "dense.toml"
    path.write_text("[swarm]\nn = 30\ndensity = 0.5\n")
    assert load_config(path).swarm.area == pytest.approx((math.sqrt(60.0),) * 2)
    config = load_config(path, ["swarm.n=1000"])
    assert config.swarm.area == pytest.approx((math.sqrt(2000.0),) * 2)
    again = tmp_path / "again.toml"
    again.write_text(config_to_toml(config))  # written with its density, not the area
    assert load_config(again) == config


def test_agent_hold_is_taken_by_either_engine_in_either_mode(tmp_path):
    path = write(tmp_path, '[swarm]\nn = 3\n[run]\nmode = "async"\n[agent]\nhold = 50\n')
    assert load_config(path).run.engine == "fast"  # the default engine: it holds too
    for sets in ([], ['run.engine="reference"'], ['run.mode="lockstep"']):
        assert load_config(path, sets).agent.hold == 50


def test_an_error_is_written_from_the_declared_type_in_its_order(tmp_path):
    """The words of an error come from the section's declared field (msgspec checks it)."""
    base = "[swarm]\nn = 3\n"
    error = load_error(tmp_path, base + '[run]\nmode = "sync"\n')
    assert error.expected == 'one of "lockstep", "async"'  # as declared, not sorted
    error = load_error(tmp_path, base + '[agent]\nanchor = "last"\n')
    assert error.expected == 'one of "newest", "first"'
    assert load_error(tmp_path, base + "[agent]\ngain = 0\n").expected == "finite float in (0, 1]"
    assert load_error(tmp_path, base + "[clocks]\nskew = 1.0\n").expected == (
        "finite float in [0, 1)"
    )
    assert load_error(tmp_path, base + "[run]\nduration = inf\n").expected == "finite float > 0"
    assert load_error(tmp_path, base + "[run]\nlog_every = true\n").expected == "int >= 0"
    # two bad keys: the first declared is the one named, whatever the file's order
    error = load_error(tmp_path, base + "[params]\nvmax = -1.0\ns1 = -1.0\n")
    assert (error.key, error.got) == ("params.s1", -1.0)
    assert load_error(tmp_path, base + "[agent]\nlaw = 3\n").expected == SPEC_EXPECTED


def test_what_a_kind_of_event_may_not_have_is_said_whatever_its_value(tmp_path):
    pause = '[swarm]\nn = 3\n[run]\nmode = "async"\n[[faults.events]]\nkind = "pause"\n'
    at = "at = 1.0\nrobots = [0]\n"
    error = load_error(tmp_path, pause + at + 'duration = 1.0\nrestart_after = "x"\n')
    assert error.key == "faults.events[0].restart_after" and 'kind = "pause"' in str(error)
    kill = pause.replace('"pause"', '"kill"')
    error = load_error(tmp_path, kill + at + "duration = -2\n")
    assert error.key == "faults.events[0].duration" and "not allowed" in str(error)
