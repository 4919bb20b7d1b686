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
import importlib
import os
import re
import sys
import typing
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any, Final

from zenform.agents.lawapi import WORLD_FIELDS, Law
from zenform.experiments.errors import ConfigError
from zenform.transport.schema import SharedSchema

RECTANGLE: Final = "rectangle"
SPEC: Final = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")
SPEC_EXPECTED: Final = '"rectangle" or a law of your own as "package.module:Name"'
MEMBERS: Final = ("initial", "shared", "step", "measure", "to_wire", "from_wire")
_KINDS: Final = {bool: "true or false", int: "an int", float: "a finite float", str: "a string"}


def is_rectangle(spec: str) -> bool:
    """Whether `spec` names the paper's law."""
    return spec == RECTANGLE


def load_law(spec: str, file: str = "<config>") -> Law:
    """The law `spec` names ("package.module:Name"), imported and checked.

    Raises:
        ConfigError: `spec` is malformed, its module does not import, it has no such
            name, or that is not a law (key ``agent.law``).
    """

    def refuse(reason: str) -> ConfigError:
        return ConfigError(file, "agent.law", SPEC_EXPECTED, spec, reason=reason)

    if not isinstance(spec, str) or SPEC.fullmatch(spec) is None:
        raise refuse("not a law's name")
    module_name, _, name = spec.partition(":")
    try:
        module = _import(module_name, file)
    except Exception as exc:  # the user's module: any error it raises is theirs to see
        raise refuse(f"cannot import {module_name}: {type(exc).__name__}: {exc}") from exc
    found = getattr(module, name, None)
    if found is None:
        raise refuse(f"{module_name} has no {name}")
    missing = [m for m in MEMBERS if not callable(getattr(found, m, None))]
    if missing:
        raise refuse(f"{name} is not a law: no {', '.join(missing)}")
    if not isinstance(getattr(found, "schema", None), SharedSchema):
        raise refuse(f"{name}.schema is not a zenform.transport.schema.SharedSchema")
    params = getattr(found, "Params", None)
    if not (isinstance(params, type) and dataclasses.is_dataclass(params)):
        raise refuse(f"{name}.Params is not a dataclass")
    if not isinstance(getattr(found, "name", None), str):
        raise refuse(f"{name}.name is not a string")
    if not isinstance(found, type):
        return typing.cast(Law, found)
    try:
        law = found()
    except Exception as exc:  # the user's constructor
        raise refuse(f"{name}() fails: {type(exc).__name__}: {exc}") from exc
    return typing.cast(Law, law)


def _import(module_name: str, file: str) -> ModuleType:
    """Import `module_name`; failing that, from the config's directory or the working one."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        top = module_name.partition(".")[0]
        if exc.name != top:
            raise  # found, but it imports something missing: the user's to see
    here = [str(Path(file).resolve().parent)] if Path(file).is_file() else []
    extra = [p for p in (*here, os.getcwd()) if p not in sys.path]
    sys.path[:0] = extra
    try:
        return importlib.import_module(module_name)
    finally:
        for p in extra:
            sys.path.remove(p)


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


def params_of(law: Law, values: Mapping[str, Any], n: int, T: float, vmax: float, r: float) -> Any:
    """The law's `Params` from checked `[law]` values and the world's own."""
    world = {"n": n, "T": T, "vmax": vmax, "r": r}
    names = {f.name for f in dataclasses.fields(law.Params)}
    return law.Params(**values, **{k: v for k, v in world.items() if k in names})
