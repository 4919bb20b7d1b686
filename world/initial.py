"""Initial conditions: positions uniform in a box (redrawn until connected), headings, K_i."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from zenform.world import seeds
from zenform.world.errors import InitialConditionError
from zenform.world.spatial import is_connected

MAX_DRAWS = 10_000  # redraws of random positions before giving up


@dataclass(frozen=True)
class InitialConditions:
    """The state of the swarm at k = 0.

    Attributes:
        positions: (n, 2) p_i(0), m.
        headings: (n,) Theta_i(0) = psi_i(0) in [0, pi), rad.
        phi: (n,) phi_i(0) in [0, pi), rad.
        K: (n,) K_i(0) in 1..n.
    """

    positions: np.ndarray
    headings: np.ndarray
    phi: np.ndarray
    K: np.ndarray

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.positions)


def draw_initial(
    n: int,
    r: float,
    seed: int,
    *,
    K_range: tuple[int, int],
    area: tuple[float, float],
    K_init: Sequence[int] | None = None,
    positions: Sequence[Sequence[float]] | None = None,
    headings: Sequence[float] | None = None,
) -> InitialConditions:
    """Draw (or take) the initial conditions of a run.

    Args:
        n: number of robots.
        r: communication radius; random positions are redrawn until the r-disk graph
            is connected (Assumption 2.1 at k = 0).
        seed: the run's seed; each quantity draws from its own stream.
        K_range: inclusive range of the uniform random K_i(0).
        area: (width, height) of the box [0, w] x [0, h] for random positions.
        K_init: explicit K_i(0), overrides K_range.
        positions: explicit p_i(0), overrides area; must be connected.
        headings: explicit Theta_i(0).

    Returns:
        The initial conditions.

    Raises:
        InitialConditionError: explicit positions are not connected, or no connected
            random draw was found in MAX_DRAWS tries.
    """
    if positions is not None:
        p0 = np.asarray(positions, dtype=float).reshape(n, 2)
        if not is_connected(p0, r):
            raise InitialConditionError(f"the explicit positions are not connected at r = {r}")
    else:
        rng = seeds.stream(seed, seeds.POSITIONS)
        size = np.asarray(area, dtype=float)
        for _ in range(MAX_DRAWS):
            p0 = rng.uniform(0.0, 1.0, size=(n, 2)) * size
            if is_connected(p0, r):
                break
        else:
            raise InitialConditionError(
                f"no connected start for n = {n} in area {area} at r = {r} after {MAX_DRAWS} draws"
            )
    if headings is not None:
        theta0 = np.asarray(headings, dtype=float)
    else:
        theta0 = seeds.stream(seed, seeds.HEADINGS).uniform(0.0, math.pi, size=n)
    phi0 = seeds.stream(seed, seeds.ORIENTATIONS).uniform(0.0, math.pi, size=n)
    if K_init is not None:
        K0 = np.asarray(K_init, dtype=np.int64)
    else:
        lo, hi = K_range
        K0 = seeds.stream(seed, seeds.ROW_LENGTHS).integers(lo, hi, endpoint=True, size=n)
    return InitialConditions(p0, theta0, phi0, K0)
