"""The robot: the paper's control law (pure), its state, and the agent runtime."""
