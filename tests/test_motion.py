import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from zenform.agents.motion import predict
from zenform.world.kinematics import integrate

coord = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
speed = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)


@given(coord, coord, speed, speed, st.sampled_from([0.01, 0.1, 0.25]), st.sampled_from([0.5, 2.0]))
def test_the_robots_prediction_is_the_worlds_integration_bit_for_bit(x, y, vx, vy, dt, vmax):
    world = integrate(np.array([[x, y]]), np.array([[vx, vy]]), dt, vmax)[0]
    assert predict(x, y, vx, vy, dt, vmax) == (world[0], world[1])


def test_speed_is_clipped_to_vmax():
    x, y = predict(0.0, 0.0, 30.0, 40.0, 1.0, 5.0)
    assert np.hypot(x, y) == np.float64(5.0)
