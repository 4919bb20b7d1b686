"""The world: kinematics, range-limited delivery, initial conditions, the simulator."""
