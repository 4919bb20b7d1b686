"""Definition 2.1 of the paper as a metric: fit a rectangular lattice to robot positions.

A lattice with row length ``K`` for ``n`` robots, spacing ``s1`` along a row and ``s2``
between rows (eq. (2) of the paper), has ``R = ceil(n / K)`` rows. Every row has ``K``
sites spaced ``s1`` on a straight line, the rows are parallel and ``s2`` apart, and all of
them are full except possibly the last one, which holds ``m = n - (R - 1) K`` robots
packed flush against one end of the row. The lattice may be rotated by any angle,
mirrored (the rows may stack to either side of the first row) and translated.

``fit_lattice`` finds the lattice of that shape closest to a snapshot of positions and
reports the largest distance of a robot from its assigned site (``LatticeFit.error``):
the formation has converged in the sense of Definition 2.1 when that error goes to 0.

Algorithm (iterative closest point with an optimal one-to-one assignment):

1. Estimate the row direction modulo a quarter turn from the nearest-neighbour vectors
   (their angles times 4, averaged on the circle); when those disagree, the principal
   axis of the points is tried as well.
2. Starting candidates: the template lattice, centred on the robots' centroid, turned
   onto each estimate by each of the four quarter turns, with each sign of the row
   stacking. A half turn swaps the stacking sign and the side of the partial row, so
   these cover every mirror image and both sides; identical layouts are tried once.
3. Rank the candidates by a cheap proxy (the 1-D optimal-transport cost between robots
   and sites projected on the lattice axes and diagonals), give the best few an optimal
   assignment of robots to sites (``scipy.optimize.linear_sum_assignment``, squared
   distances) and a rotation refit by 2-D Procrustes (Kabsch, no reflection; with a
   complete assignment the best translation keeps the centroids aligned).
4. Iterate assignment and rotation for the two best of those, until the assignment stops
   changing (or the squared error stops improving).
5. Report the candidate with the smallest maximum robot-to-site distance.

Above ``DENSE_MAX_ROBOTS`` robots the n x n assignment is replaced (its cost matrix alone
is 800 MB at n = 10,000): when every robot's nearest site is a different one, that is
the optimal assignment itself; when at most ``CONFLICT_MAX_ROBOTS`` robots share their
nearest site, the others keep theirs and those robots get the sites left over by an
optimal assignment among themselves; beyond that, a one-to-one assignment by rank
(robots sorted across the rows, cut into rows, sorted along each). Every one is one to
one, so the reported error is still the largest distance of a robot from its own site:
a swarm on a lattice gets the same assignment, hence the same fit, as the dense path;
a scattered one can only read a larger error than the optimal assignment would give,
never a smaller, so it still reads as not formed. (The sparse LAPJVsp of
scipy.sparse.csgraph was tried first: it did not return on some lattice inputs.)

The error is always finite (the robots may be anywhere), and 0 up to rounding for robots
on a lattice of the requested shape. Time per call at n = 40 is about 1 ms
(`experiments/bench/metric.py` measures n = 100 to 10,000).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from numbers import Integral

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

__all__ = [
    "FORMED_TOLERANCE",
    "LatticeFit",
    "fit_lattice",
    "formation_error",
    "is_formed",
    "is_formed_strict",
]

FORMED_TOLERANCE: float = 0.05
"""Fraction of ``min(s1, s2)`` (dimensionless) within which a robot counts as on its site."""

MAX_ICP_ITERATIONS: int = 10
"""Upper bound on assignment / rotation rounds for each refined starting candidate."""

ICP_MIN_IMPROVEMENT: float = 0.01
"""Relative decrease of the sum of squared distances (dimensionless) below which the
assignment / rotation rounds of a candidate stop early."""

SCREEN_CANDIDATES: int = 6
"""How many starting candidates (best by the projection proxy) get a first assignment."""

REFINE_CANDIDATES: int = 2
"""How many of the screened starting candidates are iterated to convergence."""

LAYOUT_CACHE_SIZE: int = 64
"""How many (n, K, s1, s2) template layout sets are kept between calls."""

ORIENTATION_AGREEMENT: float = 0.9
"""Resultant length (0..1, dimensionless) of the quarter-turn-folded nearest-neighbour
angles below which the principal axis is tried as a second orientation estimate."""

DEDUP_DECIMALS: int = 9
"""Decimal places (in units of ``max(s1, s2)``) used to detect identical candidate layouts."""

MAX_ABS_VALUE: float = 1e100
"""Largest accepted magnitude of a coordinate or spacing (same units as ``s1``): beyond it
squared distances could overflow and the error would stop being finite."""

DENSE_MAX_ROBOTS: int = 200
"""Largest swarm whose assignments are solved densely (n x n, exactly as always)."""

CONFLICT_MAX_ROBOTS: int = 200
"""Most robots sharing their nearest site whose sites are assigned optimally among the
sites left over (a dense problem of that many robots); beyond, by rank."""

_TWO_PI: float = 2.0 * math.pi


@dataclass(frozen=True)
class LatticeFit:
    """The best rectangular lattice found for a snapshot of robot positions.

    The site of row ``r``, column ``c`` is ``origin + c * s1 * l(theta) + r * s2 * u``, where
    ``u`` is one of the two unit normals of ``l(theta)`` (the lattice may be mirrored). The
    partial row, if any, is the last row and occupies columns ``0 .. rows[-1] - 1``: the
    direction ``theta`` is chosen so that the partial row is flush with column 0.

    Attributes:
        error: Largest distance of a robot from its assigned site, in the units of ``s1``.
        K: Row length of the fitted lattice.
        rows: Robots per row, the first (full) row first, the partial row (if any) last.
        theta: Direction of the rows, ``l(theta) = [cos(theta), sin(theta)]``, in radians,
            in ``[0, 2π)``.
        sites: ``(n, 2)`` array, the site assigned to robot ``i`` (index = robot id), in the
            world frame.
        row_of: ``(n,)`` int array, the row index (0 = first row) of each robot's site.
        col_of: ``(n,)`` int array, the column index of each robot's site.
    """

    error: float
    K: int
    rows: tuple[int, ...]
    theta: float
    sites: NDArray[np.float64] = field(compare=False, repr=False)
    row_of: NDArray[np.intp] = field(compare=False, repr=False)
    col_of: NDArray[np.intp] = field(compare=False, repr=False)


def fit_lattice(
    points: ArrayLike,
    s1: float,
    s2: float,
    K: int | None = None,
    strict: bool = False,
    shift: float = 0.0,
) -> LatticeFit:
    """Best lattice fit; K=None tries every K in 1..n and returns the smallest error.

    Args:
        points: ``(n, 2)`` robot positions, index = robot id, finite.
        s1: Spacing of the sites along a row, ``> 0``.
        s2: Spacing between rows, ``> 0``.
        K: Row length of the lattice, in ``1..n``; ``None`` tries every row length and
            returns the fit with the smallest error (on an exact tie, the smaller ``K``).

        strict: Only the lattices of (2) as printed: rows stacked along +l(phi-bar), that
            is counter-clockwise of the rows' direction l(theta), the partial row at the
            end the rows start from (no mirror images); `is_formed_strict` then also
            asks that phi-bar = theta + pi/2 lie in [0, pi).
        shift: every other row (the second, the fourth, …) moved this many s1 along the
            rows: 0 for (2), 1/2 for the triangular and diamond lattices (docs/patterns.md).

    Returns:
        The best lattice fit found.

    Raises:
        ValueError: If ``points`` is not a finite ``(n, 2)`` array with ``n >= 1``, if
            ``s1`` or ``s2`` is not a finite positive number, or if ``K`` is not an integer
            in ``1..n``.
    """
    pts = _validate_points(points)
    s1f, s2f = _validate_spacings(s1, s2)
    n = pts.shape[0]
    if K is None:
        best = _fit_fixed_k(pts, s1f, s2f, 1, strict, shift)
        for k in range(2, n + 1):
            fit = _fit_fixed_k(pts, s1f, s2f, k, strict, shift)
            if fit.error < best.error:
                best = fit
        return best
    return _fit_fixed_k(pts, s1f, s2f, _validate_k(K, n), strict, shift)


def formation_error(points: ArrayLike, s1: float, s2: float, K: int) -> float:
    """Largest distance of a robot from its site in the best lattice with row length K.

    Args:
        points: ``(n, 2)`` robot positions, index = robot id, finite.
        s1: Spacing of the sites along a row, ``> 0``.
        s2: Spacing between rows, ``> 0``.
        K: Row length of the lattice, in ``1..n``.

    Returns:
        The fit error, in the units of ``s1``; always finite, 0 (up to rounding) on an
        exact lattice.

    Raises:
        ValueError: On bad input, as for `fit_lattice`.
    """
    if K is None:
        raise ValueError("formation_error: K must be an integer in 1..n, got None")
    return fit_lattice(points, s1, s2, K).error


def is_formed(fit: LatticeFit, s1: float, s2: float, consensus_K: int | None) -> bool:
    """Whether the fit is within tolerance and of the row length the robots agree on.

    True iff ``fit.error <= FORMED_TOLERANCE * min(s1, s2)`` and ``consensus_K == fit.K``;
    ``consensus_K = None`` (no consensus) gives False.

    Args:
        fit: A lattice fit, from `fit_lattice`.
        s1: Spacing of the sites along a row, ``> 0``.
        s2: Spacing between rows, ``> 0``.
        consensus_K: The row length the robots agree on, or ``None`` if they do not agree.

    Returns:
        Whether the robots stand on a lattice of the agreed row length.

    Raises:
        ValueError: If ``s1`` or ``s2`` is not a finite positive number.
    """
    s1f, s2f = _validate_spacings(s1, s2)
    if consensus_K is None or consensus_K != fit.K:
        return False
    return bool(fit.error <= FORMED_TOLERANCE * min(s1f, s2f))


def is_formed_strict(fit: LatticeFit, s1: float, s2: float, consensus_K: int | None) -> bool:
    """Definition 2.1 read literally: (2) exactly as printed, phi-bar in [0, pi).

    `is_formed` for a fit made with ``strict=True``, and phi-bar = theta + pi/2 in
    [0, pi) unless every row is full (then theta and theta + pi describe the same sites,
    and one of them is in range).

    Args:
        fit: A lattice fit from `fit_lattice(..., strict=True)`.
        s1: Spacing of the sites along a row, ``> 0``.
        s2: Spacing between rows, ``> 0``.
        consensus_K: The row length the robots agree on, or ``None``.

    Returns:
        Whether the robots stand on a lattice of (2) exactly as printed.
    """
    if not is_formed(fit, s1, s2, consensus_K):
        return False
    if all(row == fit.K for row in fit.rows):
        return True
    phi_bar = (fit.theta + math.pi / 2) % _TWO_PI
    return phi_bar < math.pi


# --------------------------------------------------------------------------- validation


def _validate_points(points: ArrayLike) -> NDArray[np.float64]:
    try:
        pts = np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"points must be an (n, 2) array of numbers: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (n, 2), got shape {pts.shape}")
    if pts.shape[0] < 1:
        raise ValueError("points must hold at least one robot, got an empty array")
    if not np.all(np.isfinite(pts)):
        bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
        raise ValueError(f"points must be finite; robots {bad.tolist()} are not")
    if float(np.max(np.abs(pts))) > MAX_ABS_VALUE:
        raise ValueError(f"points must have coordinates of magnitude <= {MAX_ABS_VALUE:g}")
    return pts


def _validate_spacings(s1: float, s2: float) -> tuple[float, float]:
    out = []
    for name, value in (("s1", s1), ("s2", s2)):
        if isinstance(value, bool):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
        try:
            v = float(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a positive number, got {value!r}") from exc
        if not math.isfinite(v) or v <= 0.0 or v > MAX_ABS_VALUE:
            raise ValueError(
                f"{name} must be a finite number > 0 and <= {MAX_ABS_VALUE:g}, got {value!r}"
            )
        out.append(v)
    return out[0], out[1]


def _validate_k(K: object, n: int) -> int:
    if isinstance(K, bool) or not isinstance(K, Integral):
        raise ValueError(f"K must be an integer in 1..{n}, got {K!r}")
    k = int(K)
    if not 1 <= k <= n:
        raise ValueError(f"K must be in 1..n = 1..{n}, got {k}")
    return k


# --------------------------------------------------------------------------- fitting


def _rows_for(n: int, k: int) -> tuple[int, ...]:
    n_rows = -(-n // k)
    return (k,) * (n_rows - 1) + (n - (n_rows - 1) * k,)


def _template(n: int, k: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Row and column index of each site, the partial last row flush with column 0."""
    idx = np.arange(n, dtype=np.intp)
    return idx // k, idx % k


def _orientation_estimates(centered: NDArray[np.float64], shift: float = 0.0) -> list[float]:
    """Row direction candidates modulo a quarter turn, best first.

    With rows shifted (`shift`), the nearest neighbours of a triangular lattice lie a
    sixth of a turn apart: each of their three directions is a candidate too.
    """
    n = centered.shape[0]
    if n < 2:
        return [0.0]
    _, nn = cKDTree(centered).query(centered, k=2)
    vec = centered[nn[:, 1]] - centered
    length = np.hypot(vec[:, 0], vec[:, 1])
    keep = length > 0.0
    estimates: list[float] = []
    agreement = 0.0
    if np.any(keep):
        ang = np.arctan2(vec[keep, 1], vec[keep, 0])
        z = np.mean(np.exp(4j * ang))
        agreement = float(abs(z))
        estimates.append(float(np.angle(z)) / 4.0 if agreement > 0.0 else 0.0)
    if shift and np.any(keep):
        z6 = np.mean(np.exp(6j * ang))
        if abs(z6) > 0.0:
            sixth = float(np.angle(z6)) / 6.0
            estimates.extend(sixth + turn * math.pi / 3.0 for turn in range(3))
    if agreement < ORIENTATION_AGREEMENT or shift:
        cov = centered.T @ centered
        eigval, eigvec = np.linalg.eigh(cov)
        major = eigvec[:, int(np.argmax(eigval))]
        estimates.append(float(math.atan2(major[1], major[0])))
    return estimates


def _fit_fixed_k(
    pts: NDArray[np.float64], s1: float, s2: float, k: int, strict: bool = False,
    shift: float = 0.0,
) -> LatticeFit:  # fmt: skip
    n = pts.shape[0]
    rows = _rows_for(n, k)
    row_idx, col_idx = _template(n, k)
    centroid = pts.mean(axis=0)
    if n == 1:
        return _make_fit(0.0, k, rows, 0.0, pts.copy(), row_idx, col_idx)
    centered = pts - centroid
    z = centered[:, 0] + 1j * centered[:, 1]  # robots as complex numbers, centroid at 0

    # Starting candidates: every distinct layout turned onto every orientation estimate.
    layouts = _layouts(n, k, s1, s2, shift)
    if strict:
        layouts = tuple(layout for layout in layouts if layout.counter_clockwise)
    starts: list[tuple[_Layout, complex]] = []
    for theta0 in _orientation_estimates(centered, shift):
        u0 = complex(math.cos(theta0), math.sin(theta0))
        starts.extend((layout, layout.turn * u0) for layout in layouts)

    # Pre-screening by a cheap proxy of the assignment cost: the squared 1-D Wasserstein
    # distances between robots and sites projected on the lattice's axes and diagonals
    # (in the candidate's frame). It tells the side of the partial row, the stacking
    # sign and which axis the rows run along apart without solving an assignment.
    proxies = []
    for index, (layout, u) in enumerate(starts):
        zu = z * (u.conjugate() * _PROJECTION_PHASES[:, None])  # (4, n)
        proj = np.sort(zu.real, axis=1)
        proxies.append((float(np.sum((proj - layout.sorted_projections) ** 2)), index))
    proxies.sort()

    # Screening: one assignment and one rotation update from the best pre-screened
    # starts; the most promising (by sum of squared distances) are iterated further.
    best = _Best()
    screened: list[tuple[float, int, NDArray[np.intp], complex]] = []
    for _, index in proxies[:SCREEN_CANDIDATES]:
        layout, u = starts[index]
        w = layout.sites
        assign = _assign(z, w, u)
        best.offer(z, w, u, assign)
        u = _kabsch(z, w[assign], u)
        sse = best.offer(z, w, u, assign)
        screened.append((sse, index, assign, u))
    screened.sort(key=lambda item: (item[0], item[1]))
    for sse, index, assign, u in screened[:REFINE_CANDIDATES]:
        w = starts[index][0].sites
        for _ in range(MAX_ICP_ITERATIONS - 1):
            new_assign = _assign(z, w, u)
            if np.array_equal(new_assign, assign):
                break
            assign = new_assign
            best.offer(z, w, u, assign)
            u = _kabsch(z, w[assign], u)
            new_sse = best.offer(z, w, u, assign)
            if new_sse > (1.0 - ICP_MIN_IMPROVEMENT) * sse:
                break
            sse = new_sse

    placed = best.w[best.assign] * best.u
    sites = centroid + np.column_stack((placed.real, placed.imag))
    theta = math.atan2(best.u.imag, best.u.real) % _TWO_PI
    if theta >= _TWO_PI:  # float rounding of a tiny negative angle
        theta = 0.0
    return _make_fit(best.error, k, rows, theta, sites, row_idx[best.assign], col_idx[best.assign])


@dataclass(frozen=True)
class _Layout:
    """One candidate arrangement of the template, in the lattice's own frame.

    ``sites[j]`` (complex, centred on the sites' centroid) is site ``j``'s position with
    rows along +x, for one stacking sign; ``turn`` is the quarter turn (a unit complex)
    applied on top of the orientation estimate; ``sorted_projections`` is ``(4, n)``, the
    sorted projections of ``sites`` on the directions 0, π/4, π/2 and 3π/4 of that frame,
    for the pre-screening.
    """

    sites: NDArray[np.complex128]
    turn: complex
    sorted_projections: NDArray[np.float64]
    counter_clockwise: bool  # rows stack counter-clockwise of their direction, as in (2)


_PROJECTION_PHASES: NDArray[np.complex128] = np.exp(-1j * np.pi / 4.0 * np.arange(4))


@functools.lru_cache(maxsize=LAYOUT_CACHE_SIZE)
def _layouts(n: int, k: int, s1: float, s2: float, shift: float = 0.0) -> tuple[_Layout, ...]:
    """The distinct template layouts for ``n`` robots with row length ``k``.

    Each sign of the row stacking, turned by each quarter turn: a half turn swaps the
    stacking sign and the side of the partial row, so these 8 cover every mirror image and
    both sides of the partial row; layouts with identical site sets are kept once.
    """
    row_idx, col_idx = _template(n, k)
    scale = max(s1, s2)
    seen: set[bytes] = set()
    out: list[_Layout] = []
    for sign in (1.0, -1.0):
        w = (col_idx + shift * (row_idx % 2)) * s1 + 1j * (sign * s2) * row_idx
        w = w - w.mean()
        w.flags.writeable = False
        for quarter in range(4):
            turn = complex(1j**quarter)
            turned = w * turn
            key_re = np.round(turned.real / scale, DEDUP_DECIMALS) + 0.0
            key_im = np.round(turned.imag / scale, DEDUP_DECIMALS) + 0.0
            order = np.lexsort((key_im, key_re))
            key = np.concatenate((key_re[order], key_im[order])).tobytes()
            if key in seen:
                continue
            seen.add(key)
            proj = np.sort((w * _PROJECTION_PHASES[:, None]).real, axis=1)
            proj.flags.writeable = False
            out.append(_Layout(w, turn, proj, counter_clockwise=sign > 0))
    return tuple(out)


class _Best:
    """The candidate (layout, rotation, assignment) with the smallest max distance so far."""

    def __init__(self) -> None:
        self.error = math.inf
        self.w: NDArray[np.complex128] = np.zeros(0, dtype=np.complex128)
        self.u = 1.0 + 0.0j
        self.assign: NDArray[np.intp] = np.zeros(0, dtype=np.intp)

    def offer(
        self,
        z: NDArray[np.complex128],
        w: NDArray[np.complex128],
        u: complex,
        assign: NDArray[np.intp],
    ) -> float:
        """Score a candidate, keep it if it is the best so far; return its squared-sum."""
        d = z - w[assign] * u
        sq = d.real * d.real + d.imag * d.imag
        err = math.sqrt(float(sq.max()))
        if err < self.error:
            self.error, self.w, self.u, self.assign = err, w, u, assign
        return float(sq.sum())


def _assign(z: NDArray[np.complex128], w: NDArray[np.complex128], u: complex) -> NDArray[np.intp]:
    """Site index for each robot (one to one) for the sites ``w`` turned by ``u``.

    Minimises the total squared distance: densely up to ``DENSE_MAX_ROBOTS`` robots,
    above that as the module docstring says.
    """
    placed = w * u
    if z.shape[0] <= DENSE_MAX_ROBOTS:
        d = z[:, None] - placed[None, :]
        cost = d.real * d.real + d.imag * d.imag
        _, cols = linear_sum_assignment(cost)
        return cols
    return _assign_sparse(z, w, u, placed)


def _assign_sparse(
    z: NDArray[np.complex128],
    w: NDArray[np.complex128],
    u: complex,
    placed: NDArray[np.complex128],
) -> NDArray[np.intp]:
    n = z.shape[0]
    robots = np.column_stack((z.real, z.imag))
    _, nearest = cKDTree(np.column_stack((placed.real, placed.imag))).query(robots, k=1)
    nearest = np.asarray(nearest, dtype=np.intp)
    claims = np.bincount(nearest, minlength=n)
    contested = np.flatnonzero(claims[nearest] > 1)  # robots sharing their nearest site
    if contested.size == 0:  # each its own nearest site: that is the optimum
        return nearest
    if contested.size > CONFLICT_MAX_ROBOTS:
        return _assign_by_rank(z / u, w)
    # The rest keep their sites; the contested robots share the sites left over.
    free = np.flatnonzero(claims != 1)
    d = z[contested][:, None] - placed[free][None, :]
    _, cols = linear_sum_assignment(d.real * d.real + d.imag * d.imag)
    assign = nearest.copy()
    assign[contested] = free[cols]
    return assign


def _assign_by_rank(z: NDArray[np.complex128], w: NDArray[np.complex128]) -> NDArray[np.intp]:
    """A one-to-one assignment in the lattice's frame: rows by rank, columns by rank.

    The robots sorted across the rows are cut into groups of the rows' sizes (in the
    rows' order), and each group sorted along the row is matched with its row's sites.
    """
    n = z.shape[0]
    across = np.round(w.imag / max(float(np.ptp(w.imag)), 1.0), DEDUP_DECIMALS)
    sites = np.lexsort((w.real, across))  # row by row, along each row
    _, row_sizes = np.unique(across, return_counts=True)
    robots = np.argsort(z.imag, kind="stable")
    assign = np.empty(n, dtype=np.intp)
    start = 0
    for size in row_sizes.tolist():
        group = robots[start : start + size]
        group = group[np.argsort(z.real[group], kind="stable")]
        assign[group] = sites[start : start + size]
        start += size
    return assign


def _kabsch(z: NDArray[np.complex128], w: NDArray[np.complex128], u: complex) -> complex:
    """Rotation (unit complex) taking the centred sites ``w`` onto the centred robots ``z``.

    Falls back to ``u`` when the rotation is undetermined.
    """
    c = complex(np.vdot(w, z))  # sum(conj(w) * z)
    mag = abs(c)
    if mag == 0.0 or not math.isfinite(mag):
        return u
    return c / mag


def _make_fit(
    error: float,
    k: int,
    rows: tuple[int, ...],
    theta: float,
    sites: NDArray[np.float64],
    row_of: NDArray[np.intp],
    col_of: NDArray[np.intp],
) -> LatticeFit:
    sites = np.ascontiguousarray(sites, dtype=np.float64)
    row_of = np.ascontiguousarray(row_of, dtype=np.intp)
    col_of = np.ascontiguousarray(col_of, dtype=np.intp)
    for arr in (sites, row_of, col_of):
        arr.flags.writeable = False
    return LatticeFit(
        error=float(error),
        K=k,
        rows=rows,
        theta=float(theta),
        sites=sites,
        row_of=row_of,
        col_of=col_of,
    )
