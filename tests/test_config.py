import math
import pickle
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments.config import (
    AgentConfig,
    ClocksConfig,
    Config,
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
from experiments.errors import MISSING, ConfigError, ExperimentError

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

[faults]
loss = 0.1
delay = 0.02
jitter = 0.005
duplicate = 0.05
reorder = 1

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
        settle_steps=10, settle_tol=0.002, phi_tol=1e-4, cross_tol=0.1
    )
    assert config.faults == FaultsConfig(
        loss=0.0, delay=0.0, jitter=0.0, duplicate=0.0, reorder=0.0
    )
    assert config.clocks == ClocksConfig(skew=0.0, jitter=0.0, phase="aligned")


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
        settle_steps=20, settle_tol=0.01, phi_tol=1e-6, cross_tol=0.25
    )
    assert config.faults == FaultsConfig(
        loss=0.1, delay=0.02, jitter=0.005, duplicate=0.05, reorder=1.0
    )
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
            "agent": {"settle_steps": 1},
            "faults": {"loss": 1.0, "duplicate": 0, "reorder": 0.0, "delay": 0},
            "clocks": {"skew": 0.999, "jitter": 0.0},
        }
    )
    assert config.faults.loss == 1.0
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
        "start_timeout",
    }  # fmt: skip
    assert set(data["agent"]) == {"settle_steps", "settle_tol", "phi_tol", "cross_tol"}
    assert set(data["faults"]) == {"loss", "delay", "jitter", "duplicate", "reorder"}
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


def test_toml_round_trip_of_full_file(tmp_path):
    config = load_config(write(tmp_path, FULL))
    text = config_to_toml(config)
    again = load_config(write(tmp_path, text, name="resolved.toml"))
    assert again == config
    assert again.name == "paper-fig2"  # written explicitly, not taken from the new stem
    assert tomllib.loads(text) == config_to_dict(config)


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
        "run": {
            "mode": draw(st.sampled_from(["lockstep", "async"])),
            "duration": draw(positive),
            "stop_when_formed": draw(st.booleans()),
        },
        "agent": {
            "settle_steps": draw(st.integers(min_value=1, max_value=10**6)),
            "phi_tol": draw(positive),
            "cross_tol": draw(
                st.floats(min_value=0.0, max_value=0.5, exclude_min=True, exclude_max=True)
            ),
        },
        "faults": {"loss": draw(unit), "delay": draw(st.floats(0.0, 1e6)), "reorder": draw(unit)},
        "clocks": {
            "skew": draw(unit_open),
            "jitter": draw(unit_open),
            "phase": draw(st.sampled_from(["aligned", "random"])),
        },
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
        # v0 must be below vmax
        ("[swarm]\nn = 3\n[params]\nv0 = 2.0\nvmax = 2.0\n", "params.vmax"),
        ("[swarm]\nn = 3\n[params]\nv0 = 3.0\n", "params.vmax"),
        # bad choices
        ('[swarm]\nn = 3\n[run]\nmode = "sync"\n', "run.mode"),
        ("[swarm]\nn = 3\n[run]\nmode = 1\n", "run.mode"),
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


def test_later_override_wins(tmp_path):
    path = write(tmp_path, "[swarm]\nn = 5\n")
    assert load_config(path, ["seed=3", "seed=4"]).seed == 4


def test_override_can_supply_required_key(tmp_path):
    path = write(tmp_path, "seed = 1\n")
    assert load_config(path, ["swarm.n=6"]).swarm.K0 == (1, 6)


@pytest.mark.parametrize(
    "override",
    ["swarm.nn=3", "bogus=1", "swarmm.n=3", "seed.x=1", "swarm.n.x=1", "swarm=3", "source=x"],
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
