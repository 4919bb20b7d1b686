import pytest

from zenform.transport.errors import TransportError
from zenform.transport.keys import Keys, robot_of
from zenform.transport.session import Endpoints, client, hub, loopback


def test_keys_are_under_the_run_prefix_and_carry_the_robot():
    keys = Keys("fig2-1")
    for key in (keys.broadcast(3), keys.command(3), keys.pose(3), keys.deliveries(3),
                keys.setup(3), keys.agent_alive(3)):  # fmt: skip
        assert key.startswith("zenform/fig2-1/")
        assert robot_of(key) == 3
    assert robot_of(keys.control) is None
    assert robot_of(keys.world_alive) is None
    assert keys.all_deliveries == "zenform/fig2-1/world/*/deliveries"


@pytest.mark.parametrize("segment", ["03", "-1", "x", "", "1.0", "٣"])
def test_non_canonical_ids_name_no_robot(segment):
    assert robot_of(f"zenform/run/agent/{segment}/broadcast") is None


def test_a_run_named_like_a_segment_does_not_confuse_parsing():
    assert robot_of(Keys("agent").broadcast(5)) == 5
    assert robot_of(Keys("world").pose(7)) == 7


@pytest.mark.parametrize("name", ["a/b", "a*", "$x", "", "a b", "a?"])
def test_run_names_with_wildcards_are_refused(name):
    with pytest.raises(TransportError):
        Keys(name)


def test_endpoints_are_checked():
    assert hub(loopback(7447)).listen == ("tcp/127.0.0.1:7447",)
    with pytest.raises(TransportError):
        client()
    with pytest.raises(TransportError):
        Endpoints("router")
    with pytest.raises(TransportError):
        client("127.0.0.1:7447")
