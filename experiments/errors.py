"""Exceptions raised by the experiments package.

Every exception the package raises on purpose derives from :class:`ExperimentError`,
so a command-line entry point can catch that one class, print ``str(error)`` (always a
single line) and exit non-zero.
"""

from __future__ import annotations

from typing import Any, Final

__all__ = ["MISSING", "ConfigError", "ExperimentError"]

_MAX_GOT_REPR: Final = 200
"""Longest ``repr(got)`` shown in a message; longer ones are cut and end in ``...``."""


class _Missing:
    """Type of :data:`MISSING`, the ``got`` of an error about a required key that is absent."""

    _instance: _Missing | None = None

    def __new__(cls) -> _Missing:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "<missing>"

    def __reduce__(self) -> str:
        return "MISSING"


MISSING: Final = _Missing()
"""Placeholder ``got`` value of a :class:`ConfigError` about a missing required key."""


def _one_line(text: str) -> str:
    """Return ``text`` with every line break replaced by a space."""
    return " ".join(text.splitlines())


class ExperimentError(Exception):
    """Root of the exceptions raised by the experiments package."""


class ConfigError(ExperimentError):
    """A configuration file, mapping or ``--set`` override is not valid.

    ``str(error)`` is one line: ``{file}: {key}: expected {expected}, got {got!r}``, or
    ``{file}: {key}: {reason}; expected {expected}, got {got!r}`` when a ``reason`` is
    given (for example ``unknown key``). A ``repr(got)`` longer than 200 characters is
    shortened in the message (the attribute keeps the full value).

    Attributes:
        file: The config file's path, ``"--set"`` for an override, or the ``source`` name
            given to :func:`experiments.run.config.config_from_dict`.
        key: The offending key: a top-level key (``seed``), ``section.key``
            (``swarm.n``), a section name, ``<file>`` for a file that cannot be read or
            parsed, or the override text for a malformed override.
        expected: What would have been valid, in words (``int >= 1``).
        got: The offending value; :data:`MISSING` (shown as ``<missing>``) for a missing
            required key, or the underlying exception for a file that cannot be read or
            parsed.
        reason: Optional short diagnosis put before ``expected`` (``unknown key``).
    """

    def __init__(
        self, file: str, key: str, expected: str, got: object, *, reason: str | None = None
    ) -> None:
        self.file = file
        self.key = key
        self.expected = expected
        self.got = got
        self.reason = reason
        super().__init__(self._message())

    def _message(self) -> str:
        got = repr(self.got)
        if len(got) > _MAX_GOT_REPR:
            got = got[: _MAX_GOT_REPR - 3] + "..."
        reason = f"{self.reason}; " if self.reason else ""
        return _one_line(f"{self.file}: {self.key}: {reason}expected {self.expected}, got {got}")

    def __str__(self) -> str:
        return self._message()

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild_config_error, (self.file, self.key, self.expected, self.got, self.reason))


def _rebuild_config_error(
    file: str, key: str, expected: str, got: object, reason: str | None
) -> ConfigError:
    """Unpickle a :class:`ConfigError` (whose constructor takes a keyword argument)."""
    return ConfigError(file, key, expected, got, reason=reason)
