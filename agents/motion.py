"""Where a robot will be after holding a velocity: kinematics (1) as the robot reckons it.

The same floating-point operations, in the same order, as the world's integration
(`world.kinematics.integrate` on one row), so that in lockstep the position a robot
broadcasts for its next step is bit for bit the one the world will give it
(tests/test_motion.py checks this; the broker checks it every step).
"""

from __future__ import annotations

import numpy as np


def predict(
    x: float, y: float, vx: float, vy: float, dt: float, vmax: float
) -> tuple[float, float]:
    """The position after holding (vx, vy), clipped to vmax, for dt seconds (m)."""
    speed = np.hypot(vx, vy)
    scale = vmax / max(speed, np.finfo(float).tiny) if speed > vmax else 1.0
    return float(x + vx * scale * dt), float(y + vy * scale * dt)
