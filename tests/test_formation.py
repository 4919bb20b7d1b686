"""Tests for world.formation: Definition 2.1 of the paper as a lattice-fit metric."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.world import formation
from zenform.world.formation import (
    FORMED_TOLERANCE,
    LatticeFit,
    fit_lattice,
    formation_error,
    is_formed,
    is_formed_strict,
)

# Row shapes from DESIGN.md, first row first, partial row (if any) last.
SHAPES: list[tuple[int, ...]] = [
    (6, 6, 2),
    (10, 5),
    (3, 3, 3),
    (6, 6, 6, 2),
    (5, 5, 5, 5, 3),
    (4, 4, 4, 4),
    (7, 7, 7, 7, 3),
    (1,) * 10,  # a column of 10, K = 1
    (7,),  # a line of 7, K = n
    (1, 1),  # n = 2, K = 1
    (2,),  # n = 2, K = 2
    (1,),  # n = 1
]
# Shapes whose K is unique even when s1 == s2 (a straight line is both K = 1 spaced s2
# and K = n spaced s1, and n = 1 is trivially K = 1).
SHAPES_UNAMBIGUOUS_WHEN_SQUARE: list[tuple[int, ...]] = [
    shape for shape in SHAPES if shape == (1,) or (len(shape) > 1 and shape[0] > 1)
]
# s2 / s1 ratios, all != 1 so that a quarter turn is never a symmetry.
RATIOS: list[float] = [1.5, 0.7, 1.25]
NOISE_MAX = 0.01  # fraction of s1: largest displacement of a robot from its site


def tol(s1: float, s2: float) -> float:
    return FORMED_TOLERANCE * min(s1, s2)


def rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def lattice_sites(
    rows: tuple[int, ...],
    s1: float,
    s2: float,
    *,
    sign: float = 1.0,
    right: bool = False,
    columns: list[list[int]] | None = None,
) -> np.ndarray:
    """Sites of a lattice in its own frame: rows along +x, stacking along sign * y.

    ``columns[r]`` overrides the columns used by row ``r``; otherwise a partial row is
    flush left (``right=False``) or right.
    """
    K = max(rows)
    pts = []
    for r, count in enumerate(rows):
        if columns is not None and columns[r] is not None:
            cols = columns[r]
        elif right:
            cols = list(range(K - count, K))
        else:
            cols = list(range(count))
        pts.extend((c * s1, sign * r * s2) for c in cols)
    return np.array(pts, dtype=float)


def place(
    local: np.ndarray,
    theta: float,
    offset: tuple[float, float],
    noise: float,
    rng: np.random.Generator,
    scale: float,
) -> np.ndarray:
    """Rotate, translate, add noise of at most noise * scale per robot, shuffle."""
    pts = local @ rotation(theta).T + np.asarray(offset)
    n = len(pts)
    ang = rng.uniform(0.0, 2.0 * math.pi, n)
    mag = rng.uniform(0.0, noise * scale, n)
    pts = pts + np.column_stack((mag * np.cos(ang), mag * np.sin(ang)))
    return pts[rng.permutation(n)]


def check_fit_geometry(fit: LatticeFit, points: np.ndarray, s1: float, s2: float) -> None:
    """The fit's sites form the lattice it claims, with the partial row at columns 0.."""
    n = len(points)
    assert fit.sites.shape == (n, 2)
    assert fit.row_of.shape == (n,) and fit.col_of.shape == (n,)
    assert 0.0 <= fit.theta < 2.0 * math.pi
    dist = np.hypot(*(points - fit.sites).T)
    assert fit.error == pytest.approx(float(dist.max()), abs=1e-9)
    # One robot per site, and the sites are exactly rows x columns of the template.
    pairs = sorted(zip(fit.row_of.tolist(), fit.col_of.tolist(), strict=True))
    expected = sorted((r, c) for r, count in enumerate(fit.rows) for c in range(count))
    assert pairs == expected
    assert sum(fit.rows) == n and fit.rows[0] == fit.K
    assert all(count == fit.K for count in fit.rows[:-1]) and 1 <= fit.rows[-1] <= fit.K
    # Geometry: site = origin + col * s1 * l(theta) + row * s2 * normal, normal = ±l(theta + π/2).
    along = np.array([math.cos(fit.theta), math.sin(fit.theta)])
    across = np.array([-along[1], along[0]])
    origin_guess = fit.sites - np.outer(fit.col_of * s1, along)
    if n > 1 and fit.row_of.max() > 0:
        i = int(np.argmax(fit.row_of))
        j = int(np.argmin(fit.row_of))
        step = (origin_guess[i] - origin_guess[j]) / (fit.row_of[i] - fit.row_of[j])
        sign = 1.0 if step @ across > 0 else -1.0
    else:
        sign = 1.0
    model = (
        fit.sites[0]
        + np.outer((fit.col_of - fit.col_of[0]) * s1, along)
        + np.outer((fit.row_of - fit.row_of[0]) * s2 * sign, across)
    )
    np.testing.assert_allclose(fit.sites, model, atol=1e-9 * max(s1, s2, 1.0))


# ----------------------------------------------------------------------------- accepts


@settings(max_examples=120, deadline=None)
@given(
    shape=st.sampled_from(SHAPES),
    ratio=st.sampled_from(RATIOS),
    s1=st.floats(0.3, 4.0),
    theta=st.floats(0.0, 2.0 * math.pi),
    offset=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
    noise=st.floats(0.0, NOISE_MAX),
    sign=st.sampled_from([1.0, -1.0]),
    right=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_fit_finds_shape_of_noisy_transformed_lattice(
    shape, ratio, s1, theta, offset, noise, sign, right, seed
):
    s2 = ratio * s1
    rng = np.random.default_rng(seed)
    local = lattice_sites(shape, s1, s2, sign=sign, right=right)
    points = place(local, theta, offset, noise, rng, s1)
    fit = fit_lattice(points, s1, s2)
    assert fit.K == shape[0]
    assert fit.rows == shape
    assert fit.error <= tol(s1, s2)
    assert is_formed(fit, s1, s2, shape[0])
    check_fit_geometry(fit, points, s1, s2)
    assert formation_error(points, s1, s2, shape[0]) == pytest.approx(fit.error, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    shape=st.sampled_from(SHAPES_UNAMBIGUOUS_WHEN_SQUARE),
    s=st.floats(0.3, 4.0),
    theta=st.floats(0.0, 2.0 * math.pi),
    noise=st.floats(0.0, NOISE_MAX),
    sign=st.sampled_from([1.0, -1.0]),
    right=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_fit_finds_shape_with_equal_spacings(shape, s, theta, noise, sign, right, seed):
    rng = np.random.default_rng(seed)
    points = place(
        lattice_sites(shape, s, s, sign=sign, right=right), theta, (3, -7), noise, rng, s
    )
    fit = fit_lattice(points, s, s)
    assert fit.K == shape[0]
    assert fit.rows == shape
    assert fit.error <= tol(s, s)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("right", [False, True])
def test_exact_lattice_fits_to_rounding_either_sign_either_side(shape, sign, right):
    s1, s2 = 1.0, 1.5
    rng = np.random.default_rng(len(shape) * 7 + int(sign > 0) + 2 * int(right))
    points = place(lattice_sites(shape, s1, s2, sign=sign, right=right), 0.3, (5, 5), 0, rng, s1)
    fit = fit_lattice(points, s1, s2, K=shape[0])
    assert fit.error < 1e-9
    assert fit.rows == shape
    check_fit_geometry(fit, points, s1, s2)
    # The fitted sites are the robots' own positions, and the partial row is reported
    # flush with column 0 whichever side it was built on.
    np.testing.assert_allclose(fit.sites, points, atol=1e-9)
    last = fit.row_of == len(shape) - 1
    assert sorted(fit.col_of[last].tolist()) == list(range(shape[-1]))


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("right", [False, True])
@pytest.mark.parametrize("shape", [(6, 6, 2), (7, 7, 7, 7, 3), (10, 5)])
def test_partial_row_side_and_row_sign_all_accepted(sign, right, shape):
    s1, s2 = 2.0, 1.4
    rng = np.random.default_rng(11)
    points = place(lattice_sites(shape, s1, s2, sign=sign, right=right), 4.0, (0, 0), 0.01, rng, s1)
    fit = fit_lattice(points, s1, s2)
    assert (fit.K, fit.rows) == (shape[0], shape)
    assert fit.error <= tol(s1, s2)
    assert formation_error(points, s1, s2, shape[0]) <= tol(s1, s2)


def test_single_robot_is_a_lattice_anywhere():
    for p in ([[0.0, 0.0]], [[123.4, -5e6]]):
        fit = fit_lattice(p, 1.0, 2.0)
        assert fit.error == 0.0
        assert (fit.K, fit.rows) == (1, (1,))
        np.testing.assert_array_equal(fit.sites, p)
        assert formation_error(p, 1.0, 2.0, 1) == 0.0


def test_two_robots_row_or_column_by_their_distance():
    s1, s2 = 1.0, 1.8
    u = np.array([math.cos(1.0), math.sin(1.0)])
    row_pair = np.array([[2.0, 3.0], [2.0, 3.0] + s1 * u])
    col_pair = np.array([[2.0, 3.0], [2.0, 3.0] + s2 * u])
    assert fit_lattice(row_pair, s1, s2).K == 2
    assert fit_lattice(col_pair, s1, s2).K == 1
    assert formation_error(row_pair, s1, s2, 1) == pytest.approx((s2 - s1) / 2)


def test_straight_line_is_both_column_and_row_when_spacings_equal():
    # With s1 == s2, a line of n spaced s is K = 1 (a column) and K = n (one row) alike.
    s = 0.8
    points = np.column_stack((np.arange(9) * s, np.zeros(9))) @ rotation(0.4).T
    assert formation_error(points, s, s, 1) < 1e-9
    assert formation_error(points, s, s, 9) < 1e-9
    assert fit_lattice(points, s, s).error < 1e-9


def test_error_falls_to_zero_as_robots_converge_to_a_lattice():
    s1, s2 = 1.0, 1.5
    shape = (6, 6, 6, 2)
    rng = np.random.default_rng(3)
    target = place(lattice_sites(shape, s1, s2), 0.7, (10, 10), 0.0, rng, s1)
    start = rng.uniform(0.0, 20.0, target.shape)
    spread = float(np.max(np.hypot(*(start - target).T)))
    errors = []
    for t in (0.0, 0.5, 0.9, 0.99, 0.999, 1.0):
        points = (1 - t) * start + t * target
        e = formation_error(points, s1, s2, 6)
        assert math.isfinite(e)
        # The target lattice itself is within (1 - t) * spread of every robot.
        assert e <= 2.0 * (1 - t) * spread + 1e-9
        errors.append(e)
    assert errors[0] > tol(s1, s2)
    assert errors[-2] <= tol(s1, s2)
    assert errors[-1] < 1e-9


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((7, 2)),  # all robots at one point
        np.column_stack((np.arange(12.0), np.zeros(12))),  # collinear
        np.full((5, 2), 1e9) + np.arange(10.0).reshape(5, 2),  # far from the origin
    ],
)
def test_error_is_finite_for_degenerate_snapshots(points):
    for K in (1, 2, len(points)):
        fit = fit_lattice(points, 1.0, 1.5, K)
        assert math.isfinite(fit.error)
        assert np.all(np.isfinite(fit.sites))


# ----------------------------------------------------------------------------- rejects


@pytest.mark.parametrize("shape", [(6, 6, 2), (4, 4, 4, 4), (5, 5, 5, 5, 3), (1,) * 10, (7,)])
@pytest.mark.parametrize("direction_deg", [0, 45, 90, 135, 180, 225, 270, 315])
def test_one_robot_off_by_a_fifth_of_s1_is_rejected(shape, direction_deg):
    # Sideways pushes in a single line count too: with 7 or more robots, turning the
    # line absorbs well under half of the push.
    s1, s2 = 1.0, 1.5
    rng = np.random.default_rng(direction_deg + 100 * len(shape))
    local = lattice_sites(shape, s1, s2)
    victim = int(rng.integers(len(local)))
    a = math.radians(direction_deg)
    local[victim] += 0.2 * s1 * np.array([math.cos(a), math.sin(a)])
    points = place(local, 2.1, (-3, 8), 0.0, rng, s1)
    fit = fit_lattice(points, s1, s2, K=shape[0])
    assert fit.error > tol(s1, s2)
    assert not is_formed(fit, s1, s2, shape[0])


@pytest.mark.parametrize(
    ("rows", "columns"),
    [
        ((6, 2, 6), None),  # partial row in the middle
        ((5, 5, 3, 5), None),
        ((6, 6, 2), [None, None, [2, 3]]),  # partial row not flush with a side
        ((7, 7, 3), [None, None, [2, 3, 4]]),
        ((6, 6, 2), [None, None, [0, 5]]),  # both ends, a gap in the middle
    ],
)
@pytest.mark.parametrize("ratio", [1.5, 1.0, 0.7])
def test_malformed_partial_row_is_rejected(rows, columns, ratio):
    # (A partial row *first* is not malformed: it is the mirror image, the last row.)
    s1 = 1.0
    s2 = ratio * s1
    local = lattice_sites(rows, s1, s2, columns=columns)
    rng = np.random.default_rng(len(rows))
    points = place(local, 0.9, (1, 2), 0.0, rng, s1)
    K = max(rows)
    assert formation_error(points, s1, s2, K) > tol(s1, s2)


@pytest.mark.parametrize("shape", [(6, 6, 2), (4, 4, 4, 4), (3, 3, 3), (1,) * 10])
@pytest.mark.parametrize("s2", [1.5, 0.7])
def test_rows_spaced_s1_instead_of_s2_are_rejected(shape, s2):
    s1 = 1.0
    rng = np.random.default_rng(5)
    points = place(lattice_sites(shape, s1, s1), 1.3, (0, 0), 0.0, rng, s1)
    assert formation_error(points, s1, s2, shape[0]) > tol(s1, s2)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(5, 40),
    k_frac=st.floats(0.0, 1.0),
    box=st.floats(0.01, 30.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_random_uniform_points_are_rejected(n, k_frac, box, seed):
    s1, s2 = 1.0, 1.5
    K = 1 + min(n - 1, int(k_frac * n))
    points = np.random.default_rng(seed).uniform(0.0, box, (n, 2))
    fit = fit_lattice(points, s1, s2, K)
    assert math.isfinite(fit.error)
    assert fit.error > tol(s1, s2)
    assert not is_formed(fit, s1, s2, K)


@pytest.mark.parametrize("shape", [(6, 6, 2), (6, 6, 6), (6, 6, 6, 6, 1)])
@pytest.mark.parametrize("ratio", [1.0, 1.5])
def test_lattice_with_k6_rejected_when_asked_for_k5(shape, ratio):
    s1, s2 = 1.0, ratio
    rng = np.random.default_rng(9)
    points = place(lattice_sites(shape, s1, s2), 5.0, (2, 2), 0.0, rng, s1)
    assert formation_error(points, s1, s2, 6) < 1e-9
    assert formation_error(points, s1, s2, 5) > tol(s1, s2)


# ----------------------------------------------------------------------------- is_formed


def test_is_formed_needs_consensus_on_the_fitted_k():
    s1, s2 = 1.0, 1.5
    rng = np.random.default_rng(2)
    points = place(lattice_sites((6, 6, 2), s1, s2), 0.2, (0, 0), 0.0, rng, s1)
    fit = fit_lattice(points, s1, s2, K=6)
    assert is_formed(fit, s1, s2, 6)
    assert is_formed(fit, s1, s2, np.int64(6))
    assert not is_formed(fit, s1, s2, 5)
    assert not is_formed(fit, s1, s2, 7)
    assert not is_formed(fit, s1, s2, None)


def test_is_formed_uses_tolerance_of_the_smaller_spacing():
    fit = LatticeFit(
        error=0.04,
        K=3,
        rows=(3,),
        theta=0.0,
        sites=np.zeros((3, 2)),
        row_of=np.zeros(3, dtype=np.intp),
        col_of=np.arange(3),
    )
    assert is_formed(fit, 1.0, 1.0, 3)  # 0.04 <= 0.05 * 1.0
    assert not is_formed(fit, 1.0, 0.7, 3)  # 0.04 > 0.05 * 0.7
    assert not is_formed(fit, 0.7, 1.0, 3)


def test_fit_arrays_are_read_only():
    fit = fit_lattice([[0.0, 0.0], [1.0, 0.0]], 1.0, 1.0, K=2)
    with pytest.raises(ValueError):
        fit.sites[0, 0] = 5.0


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("s1", "s2"),
    [
        (0.0, 1.0),
        (-1.0, 1.0),
        (1.0, 0.0),
        (1.0, -2.0),
        (math.nan, 1.0),
        (1.0, math.inf),
        ("a", 1.0),
        (1e200, 1.0),
        (None, 1.0),
        (True, 1.0),
    ],
)
def test_bad_spacings_raise(s1, s2):
    pts = [[0.0, 0.0], [1.0, 0.0]]
    with pytest.raises(ValueError, match=r"s1|s2"):
        fit_lattice(pts, s1, s2)
    with pytest.raises(ValueError, match=r"s1|s2"):
        formation_error(pts, s1, s2, 1)
    fit = fit_lattice(pts, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"s1|s2"):
        is_formed(fit, s1, s2, 1)


@pytest.mark.parametrize("K", [0, -1, 4, 2.5, "2", True, None])
def test_bad_k_raises(K):
    pts = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    with pytest.raises(ValueError, match="K"):
        formation_error(pts, 1.0, 1.0, K)
    if K is not None:
        with pytest.raises(ValueError, match="K"):
            fit_lattice(pts, 1.0, 1.0, K)


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((0, 2)),
        np.zeros((4, 3)),
        np.zeros(4),
        np.zeros((2, 2, 2)),
        [[0.0, 0.0], [math.nan, 1.0]],
        [[0.0, math.inf], [1.0, 1.0]],
        [[0.0, 0.0], [1.0]],
        [["a", "b"]],
        [[0.0, 0.0], [1e200, 0.0]],
    ],
)
def test_bad_points_raise(points):
    with pytest.raises(ValueError, match="points"):
        fit_lattice(points, 1.0, 1.0)
    with pytest.raises(ValueError, match="points"):
        formation_error(points, 1.0, 1.0, 1)


def test_partial_row_first_is_the_mirror_image_and_accepted():
    s1, s2 = 1.0, 1.5
    rng = np.random.default_rng(4)
    local = lattice_sites((2, 6, 6), s1, s2, columns=[[4, 5], None, None])
    points = place(local, 0.9, (1, 2), 0.0, rng, s1)
    fit = fit_lattice(points, s1, s2)
    assert (fit.K, fit.rows) == (6, (6, 6, 2))
    assert fit.error < 1e-9


# --------------------------------------------------------------------------- at scale


def _turned_lattice(n: int, K: int, noise: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    i = np.arange(n)
    sites = np.column_stack((i % K, i // K)).astype(float) * (1.0, 1.5)
    c, s = math.cos(0.4), math.sin(0.4)
    points = sites @ np.array([[c, s], [-s, c]]) + (3.0, -7.0)
    return (points + rng.normal(0.0, noise, points.shape))[rng.permutation(n)]


def _dense(monkeypatch: pytest.MonkeyPatch, points: np.ndarray, K: int) -> LatticeFit:
    """The fit of the dense n x n assignment, whatever n (today's path up to 200)."""
    with monkeypatch.context() as m:
        m.setattr(formation, "DENSE_MAX_ROBOTS", 10**9)
        return fit_lattice(points, 1.0, 1.5, K)


@pytest.mark.parametrize(("n", "K", "noise"), [(201, 20, 0.0), (450, 30, 0.005), (900, 31, 0.01)])
def test_above_200_a_formed_swarm_fits_as_the_dense_assignment_does(monkeypatch, n, K, noise):
    points = _turned_lattice(n, K, noise, seed=n)
    fit, dense = fit_lattice(points, 1.0, 1.5, K), _dense(monkeypatch, points, K)
    assert fit.error == pytest.approx(dense.error, abs=1e-12)
    assert (fit.K, fit.rows) == (dense.K, dense.rows)
    assert fit.theta == pytest.approx(dense.theta, abs=1e-12)
    assert np.array_equal(fit.row_of, dense.row_of) and np.array_equal(fit.col_of, dense.col_of)
    assert np.allclose(fit.sites, dense.sites, atol=1e-12, rtol=0.0)
    assert is_formed(fit, 1.0, 1.5, K)


def test_above_200_a_scattered_swarm_reads_as_not_formed(monkeypatch):
    n, K = 400, 20
    points = np.random.default_rng(3).uniform(0.0, 32.0, (n, 2))
    fit, dense = fit_lattice(points, 1.0, 1.5, K), _dense(monkeypatch, points, K)
    assert not is_formed(fit, 1.0, 1.5, K)
    assert fit.error >= dense.error - 1e-12  # one to one: never below the optimum's
    assert sorted(zip(fit.row_of.tolist(), fit.col_of.tolist(), strict=True)) == sorted(
        (j // K, j % K) for j in range(n)
    )  # every site taken once


def test_a_few_stragglers_keep_the_fit_one_to_one():
    n, K = 600, 24
    points = _turned_lattice(n, K, 0.01, seed=5)
    points[:5] += 4.0  # five robots off their sites, their nearest sites taken
    fit = fit_lattice(points, 1.0, 1.5, K)
    assert len(set(zip(fit.row_of.tolist(), fit.col_of.tolist(), strict=True))) == n
    assert fit.error == pytest.approx(float(np.hypot(*(points - fit.sites).T).max()))
    assert not is_formed(fit, 1.0, 1.5, K)


def test_ten_thousand_robots_formed_and_scattered():
    n, K = 10_000, 100
    points = _turned_lattice(n, K, 0.005, seed=7)
    fit = fit_lattice(points, 1.0, 1.5, K)
    assert is_formed(fit, 1.0, 1.5, K)
    assert fit.error < 0.05
    scattered = np.random.default_rng(8).uniform(0.0, 160.0, (n, 2))
    assert not is_formed(fit_lattice(scattered, 1.0, 1.5, K), 1.0, 1.5, K)


def _lattice_of_2(n: int, K: int, phi_bar: float, mirror: bool = False) -> np.ndarray:
    """The sites h_ij of (2) (rows along l(phi_bar - pi/2), stacked along +l(phi_bar))."""
    i, j = np.divmod(np.arange(n), K)
    along = np.array([math.cos(phi_bar - math.pi / 2), math.sin(phi_bar - math.pi / 2)])
    across = np.array([math.cos(phi_bar), math.sin(phi_bar)]) * (-1.0 if mirror else 1.0)
    return np.array([3.0, -2.0]) + 1.3 * i[:, None] * across + 0.9 * j[:, None] * along


@pytest.mark.parametrize("phi_bar", [0.1, 1.0, 2.0, 3.0])
def test_strict_reads_2_literally(phi_bar: float) -> None:
    s1, s2 = 0.9, 1.3
    exact = _lattice_of_2(14, 6, phi_bar)
    strict = fit_lattice(exact, s1, s2, 6, strict=True)
    assert is_formed_strict(strict, s1, s2, 6)
    # its mirror image is a lattice of Definition 2.1's shape, not of (2) as printed
    mirrored = _lattice_of_2(14, 6, phi_bar, mirror=True)
    assert is_formed(fit_lattice(mirrored, s1, s2, 6), s1, s2, 6)
    assert not is_formed_strict(fit_lattice(mirrored, s1, s2, 6, strict=True), s1, s2, 6)
    # turned by a half, phi-bar leaves [0, pi): formed, not formed literally
    turned = 2 * exact.mean(axis=0) - exact
    assert is_formed(fit_lattice(turned, s1, s2, 6), s1, s2, 6)
    assert not is_formed_strict(fit_lattice(turned, s1, s2, 6, strict=True), s1, s2, 6)


def test_strict_accepts_full_rows_either_way_round() -> None:
    full = _lattice_of_2(12, 6, 2.5)
    for points in (full, 2 * full.mean(axis=0) - full, _lattice_of_2(12, 6, 2.5, mirror=True)):
        assert is_formed_strict(fit_lattice(points, 0.9, 1.3, 6, strict=True), 0.9, 1.3, 6)


def _shifted_lattice(n: int, K: int, s1: float, s2: float, shift: float) -> np.ndarray:
    """Sites of rows of K, every other row moved `shift` s1 along (docs/patterns.md)."""
    i = np.arange(n)
    rows = i // K
    return np.column_stack(((i % K + shift * (rows % 2)) * s1, rows * s2)).astype(float)


TRIANGLE_S2 = math.sqrt(3.0) / 2.0


@pytest.mark.parametrize(
    ("n", "K", "s2"), [(30, 10, TRIANGLE_S2), (14, 5, 0.5), (9, 3, TRIANGLE_S2)]
)
@given(
    theta=st.floats(0.0, 2.0 * math.pi),
    dx=st.floats(-50.0, 50.0),
    dy=st.floats(-50.0, 50.0),
    seed=st.integers(0, 2**31),
)
@settings(max_examples=25, deadline=None)
def test_a_turned_and_moved_pattern_fits_its_own_lattice(n, K, s2, theta, dx, dy, seed):
    sites = _shifted_lattice(n, K, 1.0, s2, 0.5)
    c, s = math.cos(theta), math.sin(theta)
    points = sites @ np.array([[c, s], [-s, c]]) + [dx, dy]
    points = np.random.default_rng(seed).permutation(points)  # ids in any order
    fit = fit_lattice(points, 1.0, s2, K, shift=0.5)
    assert fit.error < 1e-6
    assert is_formed(fit, 1.0, s2, K)


@pytest.mark.parametrize("s2", [TRIANGLE_S2, 0.5])
def test_a_rectangle_is_not_a_pattern_nor_a_pattern_a_rectangle(s2):
    rectangle = _shifted_lattice(30, 10, 1.0, s2, 0.0)
    pattern = _shifted_lattice(30, 10, 1.0, s2, 0.5)
    assert not is_formed(fit_lattice(rectangle, 1.0, s2, 10, shift=0.5), 1.0, s2, 10)
    assert not is_formed(fit_lattice(pattern, 1.0, s2, 10), 1.0, s2, 10)
    assert fit_lattice(pattern, 1.0, s2, 10, shift=0.5).error < 1e-9
