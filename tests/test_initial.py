"""Initial conditions: random connected starts, explicit values, seeds."""

import math
import time

import numpy as np
import pytest

from zenform.world.errors import InitialConditionError, WorldError
from zenform.world.initial import MAX_DRAWS, draw_initial


def brute_connected(p: np.ndarray, r: float) -> bool:
    n = len(p)
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=-1)
    seen, frontier = {0}, [0]
    while frontier:
        i = frontier.pop()
        for j in range(n):
            if j not in seen and d2[i, j] <= r * r:
                seen.add(j)
                frontier.append(j)
    return len(seen) == n


def draw(seed: int = 7, n: int = 14, r: float = 3.0, **kwargs):
    kwargs.setdefault("K_range", (1, n))
    kwargs.setdefault("area", (6.0, 6.0))
    return draw_initial(n, r, seed, **kwargs)


def test_random_positions_are_in_the_area_and_connected() -> None:
    for seed in range(30):
        for (w, h), n, r in (((6.0, 6.0), 14, 3.0), ((8.0, 3.0), 20, 3.0), ((2.0, 9.0), 12, 2.5)):
            ic = draw(seed, n, r, area=(w, h))
            p = ic.positions
            assert p.shape == (n, 2)
            assert ic.n == n
            assert np.all(p[:, 0] >= 0.0) and np.all(p[:, 0] <= w), (seed, w, h)
            assert np.all(p[:, 1] >= 0.0) and np.all(p[:, 1] <= h), (seed, w, h)
            assert brute_connected(p, r), (seed, w, h)


def test_positions_fill_the_box_along_both_axes() -> None:
    # Width and height are not swapped: a wide box has wide spread in x, little in y.
    ic = draw(3, 40, 3.0, area=(12.0, 1.0))
    assert np.ptp(ic.positions[:, 0]) > 6.0
    assert np.ptp(ic.positions[:, 1]) <= 1.0


def test_same_seed_same_start() -> None:
    a, b = draw(11), draw(11)
    for name in ("positions", "headings", "phi", "K"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_different_seed_different_start() -> None:
    a, b = draw(11), draw(12)
    for name in ("positions", "headings", "phi"):
        assert not np.array_equal(getattr(a, name), getattr(b, name)), name


def test_each_quantity_draws_from_its_own_stream() -> None:
    # Changing how K is chosen leaves the positions, headings and phi of a seed alone.
    a = draw(5, K_range=(1, 14))
    b = draw(5, K_range=(3, 3), K_init=None)
    c = draw(5, K_init=[2] * 14)
    for other in (b, c):
        assert np.array_equal(a.positions, other.positions)
        assert np.array_equal(a.headings, other.headings)
        assert np.array_equal(a.phi, other.phi)
    # And explicit headings do not move phi.
    d = draw(5, headings=[0.5] * 14)
    assert np.array_equal(a.phi, d.phi)


def test_K_is_drawn_in_the_inclusive_range() -> None:
    ic = draw(1, 300, 3.0, K_range=(2, 4), area=(10.0, 10.0))
    assert np.issubdtype(ic.K.dtype, np.integer)
    assert ic.K.shape == (300,)
    assert set(ic.K.tolist()) == {2, 3, 4}  # both ends are reached


def test_K_range_of_one_value() -> None:
    ic = draw(9, K_range=(6, 6))
    assert ic.K.tolist() == [6] * 14


def test_explicit_K_positions_and_headings_are_taken() -> None:
    K_init = [1, 2, 3, 3]
    positions = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [-2.0, 0.5]]
    headings = [0.0, 0.5, 1.5, 3.0]
    for seed in (0, 1):
        ic = draw_initial(
            4,
            3.0,
            seed,
            K_range=(4, 4),
            area=(1.0, 1.0),
            K_init=K_init,
            positions=positions,
            headings=headings,
        )
        assert ic.K.tolist() == K_init
        assert np.issubdtype(ic.K.dtype, np.integer)
        assert ic.positions.tolist() == positions
        assert ic.positions.dtype == float
        assert ic.headings.tolist() == headings
        assert ic.phi.shape == (4,)


def test_explicit_positions_may_lie_outside_the_area() -> None:
    positions = [[100.0, -50.0], [101.0, -50.0]]
    ic = draw_initial(2, 1.5, 0, K_range=(1, 2), area=(1.0, 1.0), positions=positions)
    assert ic.positions.tolist() == positions


def test_headings_and_phi_are_in_zero_to_pi() -> None:
    for seed in range(20):
        ic = draw(seed, 50, 3.0, area=(8.0, 8.0))
        for name in ("headings", "phi"):
            values = getattr(ic, name)
            assert values.shape == (50,)
            assert np.all(values >= 0.0) and np.all(values < math.pi), (seed, name)
        assert np.ptp(ic.headings) > 1.0  # spread over the range, not a constant


def test_single_robot() -> None:
    ic = draw(0, 1, 1.0, area=(5.0, 5.0))
    assert ic.positions.shape == (1, 2)
    assert ic.K.tolist() == [1]


def test_disconnected_explicit_positions_raise() -> None:
    with pytest.raises(InitialConditionError, match="not connected"):
        draw_initial(
            2, 3.0, 0, K_range=(1, 2), area=(10.0, 10.0), positions=[[0.0, 0.0], [10.0, 0.0]]
        )
    with pytest.raises(InitialConditionError):
        draw_initial(
            3,
            1.0,
            0,
            K_range=(1, 3),
            area=(10.0, 10.0),
            positions=[[0.0, 0.0], [1.0, 0.0], [2.0001, 0.0]],
        )
    assert issubclass(InitialConditionError, WorldError)


def test_explicit_positions_exactly_r_apart_are_connected() -> None:
    ic = draw_initial(
        3, 1.0, 0, K_range=(1, 3), area=(10.0, 10.0), positions=[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    )
    assert ic.n == 3


def test_impossible_area_raises_in_reasonable_time() -> None:
    start = time.monotonic()
    with pytest.raises(InitialConditionError, match=str(MAX_DRAWS)):
        draw_initial(30, 1.0, 0, K_range=(1, 30), area=(1000.0, 1000.0))
    elapsed = time.monotonic() - start
    assert elapsed < 30.0, f"giving up took {elapsed:.1f} s"
