"""The world package's exceptions."""


class WorldError(Exception):
    """Root of the world package's errors."""


class InitialConditionError(WorldError):
    """No initial condition satisfies the config (e.g. no connected start was found)."""
