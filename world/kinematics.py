"""Kinematics (1): p((k+1)T) = p(kT) + V l(Theta) T, with |V| <= vmax enforced by the world."""

from __future__ import annotations

import numpy as np


def clip_velocities(velocities: np.ndarray, vmax: float) -> np.ndarray:
    """Scale each row of an (n, 2) velocity array down to length at most vmax (m/s)."""
    speed = np.hypot(velocities[:, 0], velocities[:, 1])
    scale = np.where(speed > vmax, vmax / np.maximum(speed, np.finfo(float).tiny), 1.0)
    return velocities * scale[:, None]


def integrate(positions: np.ndarray, velocities: np.ndarray, dt: float, vmax: float) -> np.ndarray:
    """Positions after holding each robot's velocity for dt seconds, eq. (1)."""
    return positions + clip_velocities(velocities, vmax) * dt
