"""The world package's exceptions."""


class WorldError(Exception):
    """Root of the world package's errors."""


class InitialConditionError(WorldError):
    """No initial condition satisfies the config (e.g. no connected start was found)."""


class BrokerError(WorldError):
    """The world broker stopped a run: a robot went missing or a process failed.

    Attributes:
        missing: the ids of the robots that did not answer in time, if any.
    """

    def __init__(self, message: str, missing: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.missing = missing
