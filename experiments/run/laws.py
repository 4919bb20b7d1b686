"""Which law a config runs (`[agent] law`), loaded and checked, and its `[law]` parameters.

`law = "rectangle"` (the default) is the paper's law, whose parameters are `[params]` and
`[agent]`. Any other value names a law of the user's own, `"package.module:Name"`: a
class implementing `agents.lawapi.Law` (instantiated without arguments) or such an
object, imported from wherever Python finds the module (an installed package,
PYTHONPATH), or else from the config file's directory or the working directory, as
`python` finds a script's neighbours. Its parameters are the fields of its `Params`
dataclass, set by the config's `[law]` table; `n`, `T`, `vmax` and `r` are the world's.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

from zenform.agents.lawapi import WORLD_FIELDS, Law, LawError
from zenform.agents.lawload import find_law
from zenform.experiments.errors import ConfigError

RECTANGLE: Final = "rectangle"
# The paper's law and its other patterns (docs/patterns.md): every other row's shift, in s1
LATTICES: Final = {RECTANGLE: 0.0, "triangle": 0.5, "diamond": 0.5}
SPEC_EXPECTED: Final = (
    '"rectangle", "triangle", "diamond" or a law of your own as "package.module:Name"'
)
_KINDS: Final = {bool: "true or false", int: "an int", float: "a finite float", str: "a string"}


def is_lattice(spec: str) -> bool:
    """Whether `spec` names the paper's law or one of its patterns (`LATTICES`)."""
    return spec in LATTICES


def default_s2(spec: str, s1: float) -> float | None:
    """The row spacing of a pattern whose config gives none (None: params.s2's default).

    The triangle's rows are √3/2 s1 apart (equilateral triangles of side s1); the
    diamond's s1/2 (a square lattice of side s1/√2, at 45° to its rows).
    """
    if spec == "triangle":
        return math.sqrt(3.0) / 2.0 * s1
    if spec == "diamond":
        return s1 / 2.0
    return None


def load_law(spec: str, file: str = "<config>") -> Law:
    """The law `spec` names ("package.module:Name"), imported and checked.

    Raises:
        ConfigError: `spec` is malformed, its module does not import, it has no such
            name, or that is not a law (key ``agent.law``).
    """
    here = [str(Path(file).resolve().parent)] if Path(file).is_file() else []
    try:
        return find_law(spec, [*here, os.getcwd()])
    except LawError as exc:
        raise ConfigError(file, "agent.law", SPEC_EXPECTED, spec, reason=str(exc)) from exc


def _field_types(params: type[Any]) -> dict[str, Any]:
    try:
        return typing.get_type_hints(params)
    except Exception:  # an annotation that does not resolve: take values as given
        return {}


def check_values(law: Law, table: Mapping[str, Any], file: str = "<config>") -> dict[str, Any]:
    """The `[law]` table checked against the law's `Params`: its keys and their types.

    Returns:
        The values, ints widened to floats where a field is a float.

    Raises:
        ConfigError: an unknown key, a key the world sets, or a value of the wrong type.
    """
    fields = {f.name: f for f in dataclasses.fields(law.Params)}
    settable = tuple(name for name in fields if name not in WORLD_FIELDS)
    types = _field_types(law.Params)
    values: dict[str, Any] = {}
    for key, value in table.items():
        where = f"law.{key}"
        if key in WORLD_FIELDS and key in fields:
            raise ConfigError(
                file, where, f"one of ({', '.join(settable)})", value,
                reason="set by the world: swarm.n, params.T, params.vmax, params.r",
            )  # fmt: skip
        if key not in fields:
            raise ConfigError(
                file, where, f"one of ({', '.join(settable)})", value, reason="unknown key"
            )
        kind = types.get(key)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if kind in _KINDS and (type(value) is not kind):
            raise ConfigError(file, where, _KINDS[kind], value)
        values[key] = value
    return values
