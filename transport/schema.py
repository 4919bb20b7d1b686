"""A law's broadcast state as the wire carries it: typed fields and their ranges, declared once.

A law declares the variables it tells its neighbours as a `SharedSchema`: a fixed-order
tuple of named fields, each an `Int`, a `Float`, a `Bool`, or an `OptionalTuple` of
those. From that one declaration the codec (`transport.codec.StateCodec`) builds both of
its decoders: the compiled one (a msgspec type, strict: no bool for an int, no string for
a number, every range that does not depend on the run's size), and the reference one
(Python checks that name the reason, in order). The codec itself knows
no law: the rectangle law's schema is in `agents.wire`.

Ranges that depend on the run (an id counted up to n) are `Int(lo, n_plus=k)`: at most
n + k, checked once n is known.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Final

from msgspec import Meta

from zenform.transport.errors import TransportError

MAX_INT: Final = 1 << 62


@dataclass(frozen=True)
class Int:
    """An int in [lo, hi], or in [lo, n + n_plus] in a run of n robots if `n_plus` is set."""

    lo: int = 0
    hi: int = MAX_INT
    n_plus: int | None = None


@dataclass(frozen=True)
class Float:
    """A finite float of magnitude at most `bound` (an int on the wire is taken)."""

    bound: float


@dataclass(frozen=True)
class Bool:
    """A bool (an int is not one)."""


Scalar = Int | Float | Bool


@dataclass(frozen=True)
class OptionalTuple:
    """A fixed-order tuple of named scalars, or None."""

    fields: tuple[tuple[str, Scalar], ...]


Kind = Scalar | OptionalTuple


def _wire_scalar(kind: Scalar) -> Any:
    if isinstance(kind, Bool):
        return bool
    if isinstance(kind, Float):
        return Annotated[float, Meta(ge=-kind.bound, le=kind.bound)]
    if kind.n_plus is not None:
        return Annotated[int, Meta(ge=kind.lo)]  # its top is n + n_plus: checked with n
    return Annotated[int, Meta(ge=kind.lo, le=kind.hi)]


def _wire_kind(kind: Kind) -> Any:
    if isinstance(kind, OptionalTuple):
        return tuple[tuple(_wire_scalar(k) for _, k in kind.fields)] | None  # type: ignore[misc]
    return _wire_scalar(kind)


@dataclass(frozen=True)
class SharedSchema:
    """The fields of a law's broadcast state, in their wire order.

    Args:
        fields: (name, kind) pairs; names unique.

    Raises:
        TransportError: no fields, or a name twice.
    """

    fields: tuple[tuple[str, Kind], ...]

    def __post_init__(self) -> None:
        names = self.names
        if not names or len(set(names)) != len(names):
            raise TransportError(f"a shared schema needs unique field names, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        """The fields' names, in order."""
        return tuple(name for name, _ in self.fields)

    def wire_type(self) -> Any:
        """The msgspec type of the shared tuple: every check that does not need n."""
        return tuple[tuple(_wire_kind(kind) for _, kind in self.fields)]  # type: ignore[misc]

    def fits(self) -> Callable[[tuple[Any, ...], int], bool]:
        """A check of the ranges that depend on n, for what the wire type accepted."""
        flat = [
            (i, kind.n_plus)
            for i, (_, kind) in enumerate(self.fields)
            if isinstance(kind, Int) and kind.n_plus is not None
        ]
        nested = [
            (i, j, sub.n_plus)
            for i, (_, kind) in enumerate(self.fields)
            if isinstance(kind, OptionalTuple)
            for j, (_, sub) in enumerate(kind.fields)
            if isinstance(sub, Int) and sub.n_plus is not None
        ]

        def fits(shared: tuple[Any, ...], n: int) -> bool:
            for i, plus in flat:
                if shared[i] > n + plus:
                    return False
            for i, j, plus in nested:
                value = shared[i]
                if value is not None and value[j] > n + plus:
                    return False
            return True

        return fits
