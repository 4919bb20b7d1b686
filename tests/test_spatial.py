"""The r-disk graph from the k-d tree, against brute force."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.world.spatial import Neighbourhoods, is_connected, neighbourhoods


def brute_adjacency(p: np.ndarray, r: float) -> np.ndarray:
    """All pairs: i != j are neighbours when ||p_i - p_j|| <= r (closed disk)."""
    diff = p[:, None, :] - p[None, :, :]
    d2 = (diff**2).sum(axis=-1)
    adjacency = d2 <= r * r
    np.fill_diagonal(adjacency, False)
    return adjacency


def brute_connected(adjacency: np.ndarray) -> bool:
    n = len(adjacency)
    if n == 0:
        return True
    seen = {0}
    frontier = [0]
    while frontier:
        i = frontier.pop()
        for j in np.flatnonzero(adjacency[i]):
            if int(j) not in seen:
                seen.add(int(j))
                frontier.append(int(j))
    return len(seen) == n


def check_against_brute_force(p: np.ndarray, r: float) -> Neighbourhoods:
    nb = neighbourhoods(p, r)
    adjacency = brute_adjacency(p, r)
    n = len(p)
    assert nb.n == n
    assert nb.start.shape == (n + 1,)
    assert nb.start[0] == 0 and nb.start[-1] == nb.links
    assert np.all(np.diff(nb.start) >= 0)
    assert nb.links == int(adjacency.sum())
    assert nb.receivers.shape == nb.senders.shape == (nb.links,)
    assert np.all(np.diff(nb.receivers) >= 0)  # grouped by receiver
    for i in range(n):
        of_i = nb.of(i)
        assert of_i.tolist() == np.flatnonzero(adjacency[i]).tolist(), i
        assert i not in of_i
        assert np.all(np.diff(of_i) > 0)  # ascending, no repeats
        assert np.all(nb.receivers[nb.start[i] : nb.start[i + 1]] == i)
    # Symmetric: j hears i exactly when i hears j.
    pairs = set(zip(nb.receivers.tolist(), nb.senders.tolist(), strict=True))
    assert pairs == {(j, i) for i, j in pairs}
    assert nb.connected() == brute_connected(adjacency)
    assert is_connected(p, r) == nb.connected()
    return nb


def test_matches_brute_force_on_random_points() -> None:
    rng = np.random.default_rng(20240601)
    for _ in range(300):
        n = int(rng.integers(0, 60))
        side = float(rng.uniform(0.5, 30.0))
        r = float(rng.uniform(0.1, 6.0))
        p = rng.uniform(-side, side, size=(n, 2))
        check_against_brute_force(p, r)


# Coordinates on a quarter-metre grid: distances of exactly r happen often and are exact.
quarter = st.integers(-24, 24).map(lambda v: v / 4)
points = st.lists(st.tuples(quarter, quarter), min_size=0, max_size=30)


@settings(max_examples=300, deadline=None)
@given(points, st.sampled_from([0.25, 0.5, 1.0, 1.25, 2.0, 2.5, 5.0]))
def test_matches_brute_force_on_grid_points(pts: list[tuple[float, float]], r: float) -> None:
    p = np.array(pts, dtype=float).reshape(-1, 2)
    check_against_brute_force(p, r)


def test_distance_exactly_r_counts() -> None:
    # A 3-4-5 triangle: robots 0 and 1 are exactly 5 apart.
    p = np.array([[0.0, 0.0], [3.0, 4.0], [100.0, 100.0]])
    nb = neighbourhoods(p, 5.0)
    assert nb.of(0).tolist() == [1]
    assert nb.of(1).tolist() == [0]
    assert nb.of(2).tolist() == []
    assert nb.links == 2
    assert neighbourhoods(p, np.nextafter(5.0, 0.0)).links == 0


def test_coincident_robots_are_neighbours_not_themselves() -> None:
    p = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]])
    nb = neighbourhoods(p, 0.5)
    assert [nb.of(i).tolist() for i in range(3)] == [[1, 2], [0, 2], [0, 1]]
    assert nb.links == 6
    assert nb.connected()


def test_of_is_ascending_whatever_the_input_order() -> None:
    # Robot 0 sits in the middle of a star; its neighbours come back in id order.
    p = np.array([[0.0, 0.0], [0.9, 0.0], [-0.5, 0.5], [0.0, -0.8], [0.3, 0.3], [-0.7, -0.1]])
    nb = neighbourhoods(p, 1.0)
    assert nb.of(0).tolist() == [1, 2, 3, 4, 5]


def test_chain_is_connected_only_with_a_closed_disk() -> None:
    n = 10
    p = np.column_stack([np.arange(n, dtype=float), np.zeros(n)])
    nb = neighbourhoods(p, 1.0)
    assert nb.connected()
    assert nb.links == 2 * (n - 1)
    assert nb.of(0).tolist() == [1]
    assert nb.of(4).tolist() == [3, 5]
    assert nb.of(n - 1).tolist() == [n - 2]

    cut = neighbourhoods(p, 0.999)
    assert cut.links == 0
    assert not cut.connected()

    # Pull one link apart: the chain breaks in two.
    p[5:, 0] += 0.5
    broken = neighbourhoods(p, 1.0)
    assert not broken.connected()
    assert broken.links == 2 * (n - 2)
    assert broken.of(4).tolist() == [3]
    assert broken.of(5).tolist() == [6]


def test_two_far_clusters_are_not_connected_until_bridged() -> None:
    rng = np.random.default_rng(5)
    a = rng.uniform(0.0, 1.0, size=(6, 2))
    b = rng.uniform(0.0, 1.0, size=(7, 2)) + np.array([20.0, 0.0])
    p = np.vstack([a, b])
    nb = neighbourhoods(p, 2.0)
    assert not nb.connected()
    assert not is_connected(p, 2.0)
    for i in range(6):
        assert nb.of(i).tolist() == [j for j in range(6) if j != i]
    for i in range(6, 13):
        assert nb.of(i).tolist() == [j for j in range(6, 13) if j != i]
    assert nb.links == 6 * 5 + 7 * 6

    bridge = np.column_stack([np.arange(2.0, 20.0, 1.5), np.full(12, 0.5)])
    assert is_connected(np.vstack([p, bridge]), 2.0)


def test_single_robot() -> None:
    nb = neighbourhoods(np.array([[3.0, -2.0]]), 4.0)
    assert nb.n == 1
    assert nb.links == 0
    assert nb.of(0).tolist() == []
    assert nb.start.tolist() == [0, 0]
    assert nb.connected()
    assert is_connected([[3.0, -2.0]], 4.0)


def test_no_robots() -> None:
    nb = neighbourhoods(np.empty((0, 2)), 4.0)
    assert nb.n == 0
    assert nb.links == 0
    assert nb.start.tolist() == [0]
    assert nb.connected()  # vacuously
    assert is_connected(np.empty((0, 2)), 4.0)


@pytest.mark.parametrize("r", [0.5, 1.0, 3.0])
def test_is_connected_takes_nested_lists(r: float) -> None:
    pts = [[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]]
    assert is_connected(pts, r) == (r >= 1.0)
