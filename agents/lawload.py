"""Finding a law of the user's own by its name, "package.module:Name", and checking it.

Used by the config (`experiments.run.laws`) and by each robot's process of a launched
run, which is told the law's name by the world at setup.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import sys
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, Final

from zenform.agents.lawapi import WORLD_FIELDS, Law, LawError
from zenform.transport.schema import SharedSchema

SPEC: Final = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")
MEMBERS: Final = ("initial", "shared", "step", "measure", "to_wire", "from_wire")


def find_law(spec: str, search: Sequence[str] = ()) -> Law:
    """The law `spec` names ("package.module:Name"), imported and checked.

    The module is imported from wherever Python finds it; failing that, from the
    directories `search` (the config's, the working one). A class is instantiated
    without arguments; an object is taken as it is.

    Raises:
        LawError: `spec` is malformed, its module does not import, it has no such
            name, or that is not a law.
    """
    if not isinstance(spec, str) or SPEC.fullmatch(spec) is None:
        raise LawError("not a law's name")
    module_name, _, name = spec.partition(":")
    try:
        module = _import(module_name, search)
    except Exception as exc:  # the user's module: any error it raises is theirs to see
        raise LawError(f"cannot import {module_name}: {type(exc).__name__}: {exc}") from exc
    found = getattr(module, name, None)
    if found is None:
        raise LawError(f"{module_name} has no {name}")
    missing = [m for m in MEMBERS if not callable(getattr(found, m, None))]
    if missing:
        raise LawError(f"{name} is not a law: no {', '.join(missing)}")
    if not isinstance(getattr(found, "schema", None), SharedSchema):
        raise LawError(f"{name}.schema is not a zenform.transport.schema.SharedSchema")
    params = getattr(found, "Params", None)
    if not (isinstance(params, type) and dataclasses.is_dataclass(params)):
        raise LawError(f"{name}.Params is not a dataclass")
    if not isinstance(getattr(found, "name", None), str):
        raise LawError(f"{name}.name is not a string")
    if not isinstance(found, type):
        return typing.cast(Law, found)
    try:
        return typing.cast(Law, found())
    except Exception as exc:  # the user's constructor
        raise LawError(f"{name}() fails: {type(exc).__name__}: {exc}") from exc


def _import(module_name: str, search: Sequence[str]) -> ModuleType:
    """Import `module_name`; failing that, from the directories `search`."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        top = module_name.partition(".")[0]
        if exc.name != top or not search:
            raise  # found, but it imports something missing: the user's to see
    extra = [p for p in search if p not in sys.path]
    sys.path[:0] = extra
    try:
        return importlib.import_module(module_name)
    finally:
        for p in extra:
            sys.path.remove(p)


def import_root(law: Law) -> str | None:
    """The directory Python imported `law`'s module from (for other processes' path)."""
    module = sys.modules.get(type(law).__module__)
    file = getattr(module, "__file__", None)
    if module is None or file is None:
        return None
    depth = module.__name__.count(".") + (2 if Path(file).stem == "__init__" else 1)
    return str(Path(file).resolve().parents[depth - 1])


def params_of(law: Law, values: Mapping[str, Any], n: int, T: float, vmax: float, r: float) -> Any:
    """The law's `Params` from checked `[law]` values and the world's own."""
    world = dict(zip(WORLD_FIELDS, (n, T, vmax, r), strict=True))
    names = {f.name for f in dataclasses.fields(law.Params)}
    return law.Params(**values, **{k: v for k, v in world.items() if k in names})
