"""`zenform sweep`: run a grid of configs over many seeds and tabulate how often they form.

A sweep file is TOML::

    name = "loss"                         # optional; default the file's stem
    base = "../configs/faults/base.toml"  # the config every run starts from, relative
                                          # to the sweep file (required)
    seeds = 30                            # int n >= 1: seeds 0..n-1; or [first, count]
    mode = "sim"                          # "sim" (default): the in-process simulator;
                                          # "launch": real processes, one run at a time
                                          # unless --workers says otherwise
    order = "seeds"                       # "seeds" (default): seed 0 of every cell, then
                                          # seed 1...; "cells": every seed of the first
                                          # cell, then the next (a sweep cut short leaves
                                          # whole cells: put the cheap ones first)

    [set]                                 # fixed overrides of every run
    "run.duration" = 300.0

    [grid]                                # swept keys: every combination x every seed
    "faults.loss" = [0.0, 0.05, 0.1]
    "agent.variant" = ["paper", "robust"]

Keys joined by ``+`` in ``[grid]`` are swept together: ``"faults.delay+faults.jitter" =
[[0.0, 0.0], [0.05, 0.025]]`` gives each key its own item of each value (plots use the
first key's item as x).

Keys of ``[set]`` and ``[grid]`` are the dotted config keys of ``--set`` (quote them:
an unquoted ``run.duration`` is a TOML sub-table, and is refused); values are TOML values
and keep their type (``1`` stays an int, ``1.0`` a float). ``seed`` cannot be set: the
sweep sets it from ``seeds``. A ``[grid]`` key holds a non-empty list of distinct values;
without a ``[grid]`` the sweep is one cell (``base``) over the seeds.

Each run is the base config, then ``[set]``, then the command line's ``--set``, then one
grid cell, then ``seed = <seed>``. Every cell's config is validated (with the first seed)
before any run starts, so a typo fails at once.

The sweep directory (``--out``) holds:

- ``sweep.json``: the resolved sweep definition (base config included). A directory
  holding results of a different definition is refused.
- ``results.jsonl``: one JSON object per finished run, appended as runs finish: ``cell``
  (its id, e.g. ``faults.loss=0.1,agent.variant=robust``), ``values`` (the cell's grid
  values), ``seed``, ``formed``, ``time_to_form``, ``formation_error``, ``final_time``,
  ``connected``, ``stop_reason``, ``disconnected_at``, the milestones ``agreed_at``,
  ``aligned_at``, ``counted_at`` and ``stage_two_at`` (docs/scaling.md), ``wall``
  (wall-clock seconds of the run) and ``error``
  (``null``, or the message of what the run raised; the outcome fields are then
  ``null``). A rerun of the same sweep skips the (cell, seed) pairs already in it (error
  rows included: delete their lines to retry them); a torn last line is dropped.
  ``zenform report DIR`` reads it too.
- ``results.csv``: the same, one row per run, in cell and seed order.
- ``table.csv``, ``table.md``: one row per cell: its values, runs (those that did not
  raise), formed, the success rate with its Wilson 95% interval, the time to form over
  the formed runs (median, mean, max), how many runs lost connectivity, and errors.
- ``<key>.png`` per swept key (but ``agent.variant``, which is drawn as one line per
  value): success rate (Wilson 95%) and median time to form (bars: min-max over the
  formed runs) against the key's values; one line per combination of the series value
  and the other keys with more than one value. Values that are not all numbers (strings,
  lists) are placed at 0, 1, ... with their values as tick labels.
- ``runs/<cell>/seed-<s>/``: the run directories of ``launch`` mode (``sim`` mode writes
  none).

Usage::

    zenform sweep SWEEP.toml [--out DIR] [--workers N | --scheduler tcp://HOST:PORT]
                             [--set KEY=VALUE ...] [--quiet]

``--out`` defaults to ``runs/<sweep file stem>``, ``--workers`` to every core in sim mode
and 1 in launch mode. ``--scheduler`` sends the runs of a sim-mode sweep to a Dask
distributed cluster instead (:mod:`experiments.sweep.cluster`): the same seeds give the same
rows, and this process alone writes results.jsonl, so resuming is the same. A live
progress bar (tqdm: done/total, rate, ETA, formed so far) is drawn on stderr when it is a
terminal, unless ``--quiet``. Ctrl-C stops the pool (pending runs are cancelled, running
ones interrupted and not recorded; a cluster's workers finish theirs, unrecorded) and
exits 130; a rerun resumes. Exit 2 for a bad sweep file or config or a scheduler that
cannot be reached (nothing is written), 1 if some run raised or the sweep stopped short
(a worker process died, the scheduler went away: every finished run is recorded, a rerun
does the rest), else 0.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import importlib
import io
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import time
import tomllib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Final, Literal, Protocol, TextIO

from tqdm import tqdm

from zenform.experiments.errors import MISSING, ConfigError, ExperimentError
from zenform.experiments.run.config import (
    OVERRIDE_FILE,
    Config,
    apply_overrides,
    config_from_dict,
    toml_value,
)
from zenform.experiments.run.rundir import write_atomic

__all__ = [
    "DEFINITION_NAME",
    "RESULTS_NAME",
    "SERIES_KEY",
    "Cell",
    "ProcessPoolRunner",
    "RunFailure",
    "RunTask",
    "Runner",
    "Sweep",
    "SweepStopped",
    "build_config",
    "default_workers",
    "execute_run",
    "expand_cells",
    "format_value",
    "open_pool",
    "parse_sweep",
    "read_results",
    "read_sweep",
    "result_row",
    "run_sweep",
    "sweep_definition",
    "validate_sweep",
]

SweepMode = Literal["sim", "launch"]

MODES: Final[tuple[SweepMode, ...]] = ("sim", "launch")
RUNNER_MODULES: Final[Mapping[SweepMode, str]] = {
    "sim": "zenform.experiments.run.simulate",
    "launch": "zenform.experiments.run.launch",
}  # the module that does a run of each mode
SWEEP_KEYS: Final = ("name", "base", "seeds", "mode", "order", "set", "grid")
SweepOrder = Literal["seeds", "cells"]
ORDERS: Final[tuple[SweepOrder, ...]] = ("seeds", "cells")
SERIES_KEY: Final = "agent.variant"  # drawn as one line per value, never on the x axis
BASE_CELL_ID: Final = "base"  # the id of the only cell of a sweep without a grid

DEFINITION_NAME: Final = "sweep.json"
RESULTS_NAME: Final = "results.jsonl"
RUNS_DIR_NAME: Final = "runs"

OUTCOME_FIELDS: Final = (
    "formed",
    "time_to_form",
    "formation_error",
    "final_time",
    "connected",
    "stop_reason",
    "disconnected_at",
    "agreed_at",  # the milestones of world.phases (docs/scaling.md)
    "aligned_at",
    "counted_at",
    "stage_two_at",
)
DODGE: Final = 0.015  # fraction of the x range between neighbouring lines of a plot
MAX_TICKS: Final = 12  # numeric x values up to this many are each a tick
MAX_DIR_NAME: Final = 120  # longest run-directory name made from a cell id

LINK: Final = "+"
"""Joins grid keys swept together: ``"faults.delay+faults.jitter" = [[0.1, 0.05], ...]``."""

_UNSAFE_IN_DIR_NAME: Final = re.compile(r"[^A-Za-z0-9._=,+\-\[\]{}]")


# --------------------------------------------------------------------------- the sweep


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep file.

    Attributes:
        name: The sweep's name (default the sweep file's stem).
        file: The sweep file, as given.
        base: The base config file: its path in the sweep file, joined to the sweep file's
            directory.
        first_seed: The first seed (int >= 0).
        seed_count: How many seeds, from ``first_seed`` on (int >= 1).
        mode: ``"sim"`` (the in-process simulator) or ``"launch"`` (real processes).
        fixed: The ``[set]`` overrides, ``(dotted key, value)`` in file order.
        grid: The ``[grid]``, ``(dotted key, values)`` in file order.
        overrides: The command line's ``--set KEY=VALUE`` texts, applied after ``fixed``.
        order: In which order the runs go: ``"seeds"`` (seed-major) or ``"cells"``
            (cell-major). It changes no result, and is not part of the definition.
    """

    name: str
    file: Path
    base: Path
    first_seed: int
    seed_count: int
    mode: SweepMode = "sim"
    fixed: tuple[tuple[str, Any], ...] = ()
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    overrides: tuple[str, ...] = ()
    order: SweepOrder = "seeds"

    @property
    def seeds(self) -> range:
        """The seeds of every cell."""
        return range(self.first_seed, self.first_seed + self.seed_count)

    @property
    def grid_keys(self) -> tuple[str, ...]:
        """The swept keys, in file order."""
        return tuple(key for key, _ in self.grid)


@dataclass(frozen=True)
class Cell:
    """One combination of the grid's values.

    Attributes:
        values: ``(dotted key, value)`` per grid key, in the grid's order.
    """

    values: tuple[tuple[str, Any], ...]

    @property
    def id(self) -> str:
        """A short stable id: ``key=value,key=value`` (``base`` for a sweep without grid)."""
        if not self.values:
            return BASE_CELL_ID
        return ",".join(f"{key}={format_value(value)}" for key, value in self.values)

    @property
    def dir_name(self) -> str:
        """The cell's id made safe (and short enough) as a directory name."""
        name = _UNSAFE_IN_DIR_NAME.sub("_", self.id)
        if len(name) > MAX_DIR_NAME:
            digest = hashlib.sha1(self.id.encode("utf-8")).hexdigest()[:10]
            name = f"{name[: MAX_DIR_NAME - 11]}-{digest}"
        return name

    def as_dict(self) -> dict[str, Any]:
        """The cell's values as plain JSON data, ``{dotted key: value}``."""
        return {key: _plain(value) for key, value in self.values}


def _freeze(value: Any) -> Any:
    """Return ``value`` with every list turned into a tuple, recursively."""
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, Mapping):
        return {k: _freeze(v) for k, v in value.items()}
    return value


def _plain(value: Any) -> Any:
    """Return ``value`` as plain JSON data: tuples become lists, recursively."""
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def format_value(value: Any) -> str:
    """Return a grid value as it appears in cell ids, tables and plot labels.

    Strings are bare, bools ``true``/``false``, numbers their shortest repr, lists
    ``[a,b]`` and tables ``{k=v}``.

    Args:
        value: A TOML value.

    Returns:
        The text.
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return value
    if isinstance(value, list | tuple):
        return "[" + ",".join(format_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ",".join(f"{k}={format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


# --------------------------------------------------------------------------- parsing


def _check_key(file: str, table: str, key: str, value: Any) -> None:
    """Raise unless ``key`` of ``[table]`` can be a config override."""
    where = f"[{table}] {key}"
    if isinstance(value, Mapping) and "." not in key:
        raise ConfigError(
            file,
            where,
            f'quoted dotted keys, e.g. "{key}.KEY" = VALUE',
            value,
            reason="a sub-table (an unquoted dotted key?)",
        )
    if "=" in key or not key.strip():
        raise ConfigError(file, where, "a dotted config key (section.key)", key)
    if key == "seed":
        raise ConfigError(
            file, where, "no seed: the sweep sets it from seeds", value, reason="not settable"
        )


def _supported(file: str, where: str, value: Any) -> None:
    """Raise unless ``value`` can be written back as a TOML override value."""
    try:
        toml_value(value)
    except TypeError as exc:
        raise ConfigError(file, where, "a string, number, bool, list or table", value) from exc


def _parse_seeds(file: str, value: Any) -> tuple[int, int]:
    """Return ``(first, count)`` of the ``seeds`` key."""
    expected = "an int n >= 1 (seeds 0..n-1) or [first, count] with first >= 0, count >= 1"

    def is_int(x: Any) -> bool:
        return isinstance(x, int) and not isinstance(x, bool)

    if is_int(value) and value >= 1:
        return 0, int(value)
    if (
        isinstance(value, list)
        and len(value) == 2
        and all(is_int(x) for x in value)
        and value[0] >= 0
        and value[1] >= 1
    ):
        return int(value[0]), int(value[1])
    raise ConfigError(file, "seeds", expected, value)


def parse_sweep(data: Mapping[str, Any], file: str | Path, overrides: Sequence[str] = ()) -> Sweep:
    """Validate a parsed sweep file (as :func:`tomllib.loads` returns it).

    Only the sweep file's own structure is checked here; whether its keys exist in a
    config and its values are valid is checked by :func:`validate_sweep`.

    Args:
        data: The sweep file's top-level table.
        file: The sweep file's path (for messages, the default name and ``base``).
        overrides: The command line's ``--set KEY=VALUE`` texts.

    Returns:
        The sweep.

    Raises:
        ConfigError: An unknown top-level key, a missing or empty ``base``, bad
            ``seeds``, an unknown ``mode``, a ``[set]`` or ``[grid]`` that is not a table,
            a grid key whose value is not a non-empty list of distinct values, a key both
            in ``[set]`` and ``[grid]``, or ``seed`` in either (``file`` is the sweep file).
    """
    path = Path(file)
    source = str(file)
    for key, value in data.items():
        if key not in SWEEP_KEYS:
            raise ConfigError(
                source, str(key), f"one of ({', '.join(SWEEP_KEYS)})", value, reason="unknown key"
            )

    name = data.get("name", path.stem or "sweep")
    if not isinstance(name, str) or not name:
        raise ConfigError(source, "name", "a non-empty string", name)

    if "base" not in data:
        raise ConfigError(source, "base", "the path of the base config", MISSING)
    base = data["base"]
    if not isinstance(base, str) or not base:
        raise ConfigError(source, "base", "the path of the base config (a string)", base)
    base_path = Path(os.path.normpath(path.parent / base))

    if "seeds" not in data:
        raise ConfigError(source, "seeds", "an int n >= 1 or [first, count]", MISSING)
    first_seed, seed_count = _parse_seeds(source, data["seeds"])

    mode = data.get("mode", "sim")
    if mode not in MODES:
        raise ConfigError(source, "mode", " or ".join(f'"{m}"' for m in MODES), mode)
    order = data.get("order", "seeds")
    if order not in ORDERS:
        raise ConfigError(source, "order", " or ".join(f'"{o}"' for o in ORDERS), order)

    fixed_table = data.get("set", {})
    if not isinstance(fixed_table, Mapping):
        raise ConfigError(source, "set", "a table [set] of dotted keys", fixed_table)
    fixed = []
    for key, value in fixed_table.items():
        _check_key(source, "set", key, value)
        _supported(source, f"[set] {key}", value)
        fixed.append((key, _freeze(value)))

    grid_table = data.get("grid", {})
    if not isinstance(grid_table, Mapping):
        raise ConfigError(source, "grid", "a table [grid] of dotted keys", grid_table)
    grid = []
    for key, values in grid_table.items():
        _check_key(source, "grid", key, values)
        where = f"[grid] {key}"
        if not isinstance(values, list) or not values:
            raise ConfigError(source, where, "a non-empty list of the values to sweep", values)
        linked = len(key.split(LINK))
        for i, value in enumerate(values):
            _supported(source, where, value)
            if linked > 1 and not (isinstance(value, list) and len(value) == linked):
                raise ConfigError(
                    source, where, f"values that are lists of {linked} (one per linked key)", value
                )
            if any(value == earlier for earlier in values[:i]):
                raise ConfigError(source, where, "distinct values", values, reason="repeated")
        if key in fixed_table:
            raise ConfigError(
                source, where, "a key either in [set] or in [grid]", values, reason="in both"
            )
        grid.append((key, _freeze(values)))

    return Sweep(
        name=name,
        file=path,
        base=base_path,
        first_seed=first_seed,
        seed_count=seed_count,
        mode=mode,
        fixed=tuple(fixed),
        grid=tuple(grid),
        overrides=tuple(overrides),
        order=order,
    )


def read_sweep(path: str | Path, overrides: Sequence[str] = ()) -> Sweep:
    """Read and parse a sweep file (see :func:`parse_sweep`); its base config must exist.

    Args:
        path: The sweep file.
        overrides: The command line's ``--set KEY=VALUE`` texts.

    Returns:
        The sweep.

    Raises:
        ConfigError: The file cannot be read, is not TOML, is not a valid sweep, or its
            ``base`` is not a file (``file`` is the sweep file).
    """
    file = str(path)
    try:
        with open(path, "rb") as stream:
            data = tomllib.load(stream)
    except OSError as exc:
        raise ConfigError(file, "<file>", "a readable TOML sweep file", exc) from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(file, "<file>", "valid UTF-8 TOML", exc) from exc
    sweep = parse_sweep(data, path, overrides)
    if not sweep.base.is_file():
        raise ConfigError(
            file, "base", "an existing config file (relative to the sweep file)", str(sweep.base)
        )
    return sweep


def expand_cells(sweep: Sweep) -> list[Cell]:
    """Every combination of the grid's values, the last key varying fastest.

    Args:
        sweep: The sweep.

    Returns:
        The cells (one cell without values for a sweep without grid).
    """
    keys = sweep.grid_keys
    combos = itertools.product(*(values for _, values in sweep.grid))
    return [Cell(tuple(zip(keys, combo, strict=True))) for combo in combos]


# --------------------------------------------------------------------------- configs


def _load_base(sweep: Sweep) -> dict[str, Any]:
    """Read the base config file's TOML (not yet validated)."""
    file = str(sweep.base)
    try:
        with open(sweep.base, "rb") as stream:
            return tomllib.load(stream)
    except OSError as exc:
        raise ConfigError(file, "<file>", "a readable TOML file", exc) from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(file, "<file>", "valid UTF-8 TOML", exc) from exc


def _apply_pairs(
    sweep: Sweep, data: Mapping[str, Any], pairs: Iterable[tuple[str, Any]], table: str
) -> dict[str, Any]:
    """Apply ``(dotted key, value)`` overrides; an unknown key names the sweep file."""
    result = dict(data)
    for key, value in pairs:
        keys = key.split(LINK)
        texts = [f"{key}={toml_value(value)}"]
        if len(keys) > 1:  # linked keys: one value each
            texts = [f"{k}={toml_value(v)}" for k, v in zip(keys, value, strict=True)]
        try:
            result = apply_overrides(result, texts, str(sweep.base))
        except ConfigError as exc:
            if exc.file != OVERRIDE_FILE:
                raise
            raise ConfigError(
                str(sweep.file), f"[{table}] {key}", exc.expected, exc.got, reason=exc.reason
            ) from exc
    return result


def build_config(sweep: Sweep, base_data: Mapping[str, Any], cell: Cell, seed: int) -> Config:
    """The config of one run: base, ``[set]``, ``--set``, the cell, then the seed.

    Args:
        sweep: The sweep.
        base_data: The base config's parsed TOML.
        cell: The grid cell.
        seed: The run's seed.

    Returns:
        The validated config (its ``source`` is the base config file).

    Raises:
        ConfigError: A ``[set]`` or ``[grid]`` key is not a config key (``file`` is the
            sweep file), or a ``--set`` override is malformed or unknown.
        ExperimentError: The run's config is not valid; the message names the sweep
            file, the cell and the seed, then the :class:`ConfigError` message.
    """
    data = _apply_pairs(sweep, base_data, sweep.fixed, "set")
    data = apply_overrides(data, sweep.overrides, str(sweep.base))
    data = _apply_pairs(sweep, data, cell.values, "grid")
    data = apply_overrides(data, [f"seed={seed}"], str(sweep.base))
    try:
        return config_from_dict(data, source=str(sweep.base))
    except ConfigError as exc:
        raise ExperimentError(f"{sweep.file}: cell {cell.id}, seed {seed}: {exc}") from exc


def validate_sweep(sweep: Sweep, cells: Sequence[Cell]) -> dict[str, Any]:
    """Check that every cell's config is valid (with the first seed) and read the base.

    Args:
        sweep: The sweep.
        cells: Its cells (:func:`expand_cells`).

    Returns:
        The base config's parsed TOML.

    Raises:
        ExperimentError: The base cannot be read, or a cell's config is not valid (see
            :func:`build_config`).
    """
    base_data = _load_base(sweep)
    for cell in cells:
        build_config(sweep, base_data, cell, sweep.first_seed)
    return base_data


def sweep_definition(sweep: Sweep, base_data: Mapping[str, Any]) -> dict[str, Any]:
    """The resolved sweep definition: what makes two sweeps' results comparable.

    The name and paths are left out (a renamed or moved sweep file with the same content
    is the same sweep); the base config's content is in, so an edited base is not.

    Args:
        sweep: The sweep.
        base_data: The base config's parsed TOML.

    Returns:
        Plain JSON data.
    """
    return {
        "mode": sweep.mode,
        "seeds": [sweep.first_seed, sweep.seed_count],
        "base_config": json.loads(json.dumps(_plain(base_data), default=str)),
        "set": [[key, _plain(value)] for key, value in sweep.fixed],
        "overrides": list(sweep.overrides),
        "grid": [[key, _plain(values)] for key, values in sweep.grid],
    }


def _canonical(value: Any) -> str:
    """One text per JSON value, for comparing definitions (NaN equal to NaN)."""
    return json.dumps(value, sort_keys=True, default=str)


def default_workers(mode: SweepMode) -> int:
    """The default number of worker processes: every core for sim, 1 for launch.

    Args:
        mode: The sweep's mode.

    Returns:
        The number of workers.
    """
    return 1 if mode == "launch" else (os.cpu_count() or 1)


# --------------------------------------------------------------------------- running


@dataclass(frozen=True)
class RunTask:
    """One run to do, small enough to send to a worker process.

    Attributes:
        cell: The grid cell.
        seed: The seed.
        config: The run's validated config.
        mode: ``"sim"`` or ``"launch"``.
        run_dir: The run directory of a launch (``None`` in sim mode).
    """

    cell: Cell
    seed: int
    config: Config
    mode: SweepMode
    run_dir: Path | None


def _finite_or_none(value: Any) -> Any:
    """Return ``value``, but ``None`` for a non-finite float (not valid JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def result_row(
    cell: Cell, seed: int, summary: Mapping[str, Any], wall_seconds: float, error: str | None
) -> dict[str, Any]:
    """The ``results.jsonl`` row of one run.

    Args:
        cell: The grid cell.
        seed: The seed.
        summary: The run's summary (empty when it raised).
        wall_seconds: Wall-clock seconds the run took.
        error: ``None``, or the message of what the run raised.

    Returns:
        ``cell``, ``values``, ``seed``, the outcome fields (``None`` after an error),
        ``wall`` and ``error``.
    """
    row: dict[str, Any] = {"cell": cell.id, "values": cell.as_dict(), "seed": seed}
    for name in OUTCOME_FIELDS:
        row[name] = None if error is not None else _finite_or_none(summary.get(name))
    row["wall"] = round(wall_seconds, 4)
    row["error"] = error
    return row


_RUNNING = False  # in a worker: whether a run is going (Ctrl-C interrupts only runs)


def _interrupt_if_running(signum: int, frame: FrameType | None) -> None:
    """SIGINT handler of a worker: interrupt a run, ignore Ctrl-C between runs."""
    if _RUNNING:
        raise KeyboardInterrupt


def _init_worker(mode: SweepMode) -> None:
    """Initialise a worker process for runs of ``mode``.

    Ctrl-C interrupts a run but not an idle worker (which would die with a traceback),
    and the runner's modules are imported now, so that no run's wall time includes them.
    """
    signal.signal(signal.SIGINT, _interrupt_if_running)
    importlib.import_module(RUNNER_MODULES[mode])


def _one_line(text: str) -> str:
    """Return ``text`` with its line breaks replaced by spaces."""
    return " ".join(text.split("\n")).strip()


def execute_run(task: RunTask) -> dict[str, Any]:
    """Do one run (in a worker process) and return its results row.

    An exception of the run becomes the row's ``error``; Ctrl-C propagates.

    Args:
        task: The run.

    Returns:
        The run's row (see :func:`result_row`).
    """
    global _RUNNING
    # Loaded before the clock starts: a Dask worker has no initializer that does it.
    importlib.import_module(RUNNER_MODULES[task.mode])
    start = time.perf_counter()
    error = None
    summary: dict[str, Any] = {}
    _RUNNING = True
    try:
        if task.mode == "sim":
            from zenform.experiments.run.simulate import run_sim

            summary = run_sim(task.config, None)
        else:
            from zenform.experiments.run.launch import launch

            assert task.run_dir is not None
            summary = launch(task.config, task.run_dir, quiet=True)
    except Exception as exc:
        message = str(exc) if isinstance(exc, ExperimentError) else f"{type(exc).__name__}: {exc}"
        error = _one_line(message) or type(exc).__name__
    finally:
        _RUNNING = False
    return result_row(task.cell, task.seed, summary, time.perf_counter() - start, error)


def read_results(path: Path) -> list[dict[str, Any]]:
    """Read a ``results.jsonl``; lines that are not a row (a torn last line) are skipped.

    Args:
        path: The file.

    Returns:
        The rows, in file order (``[]`` when the file is absent).
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read it: {exc}") from exc
    rows = []
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and isinstance(row.get("cell"), str) and "seed" in row:
            rows.append(row)
    return rows


def _drop_torn_tail(path: Path) -> None:
    """Cut a last line without its line break off ``path``, so appends start clean."""
    with open(path, "rb+") as stream:
        data = stream.read()
        if data and not data.endswith(b"\n"):
            stream.truncate(data.rfind(b"\n") + 1)


def _prepare_out(out: Path, definition: Mapping[str, Any], sweep: Sweep) -> list[dict[str, Any]]:
    """Make the sweep directory or check it holds this sweep; return the rows it has."""
    if out.exists() and not out.is_dir():
        raise ExperimentError(f"--out {out}: not a directory")
    results = out / RESULTS_NAME
    rows = read_results(results)
    if rows:
        try:
            stored = json.loads((out / DEFINITION_NAME).read_text(encoding="utf-8"))
            stored = stored["definition"]
        except (OSError, ValueError, KeyError, TypeError):
            stored = None
        if stored is None or _canonical(stored) != _canonical(definition):
            if isinstance(stored, Mapping):
                differs = [
                    k for k in definition if _canonical(stored.get(k)) != _canonical(definition[k])
                ]
                what = "different " + ", ".join(differs)
            else:
                what = f"no readable {DEFINITION_NAME}"
            raise ExperimentError(
                f"--out {out}: holds {len(rows)} results of a different sweep ({what}); "
                f"remove {out} or choose another --out"
            )
    try:
        out.mkdir(parents=True, exist_ok=True)
        if results.exists():
            _drop_torn_tail(results)
        record = {
            "name": sweep.name,
            "definition": definition,
            "sweep_file": str(sweep.file.resolve()),
            "base_file": str(sweep.base.resolve()),
        }
        write_atomic(out / DEFINITION_NAME, json.dumps(record, indent=2) + "\n")
    except OSError as exc:
        raise ExperimentError(f"--out {out}: cannot write the sweep directory: {exc}") from exc
    return rows


@dataclass
class _Tally:
    """Counts of a sweep going on, for the progress bar."""

    name: str
    total: int
    done: int
    formed: int
    errors: int

    def add(self, row: Mapping[str, Any]) -> None:
        self.done += 1
        self.formed += bool(row.get("formed"))
        self.errors += row.get("error") is not None

    def outcome(self) -> str:
        """Formed of the runs that finished (and the errors, if any)."""
        text = f"formed {self.formed}/{self.done - self.errors}"
        return text + (f", errors {self.errors}" if self.errors else "")


class SweepProgress:
    """The sweep's progress bar (tqdm): runs done of all, rate, ETA, formed so far.

    The rate and the ETA count only the runs of this invocation (a resumed sweep's
    earlier rows are its starting point). Drawn on `stream` (stderr) when it is a
    terminal, or always if `enabled`.
    """

    def __init__(self, tally: _Tally, stream: TextIO | None = None, enabled: bool | None = None):
        out = stream if stream is not None else sys.stderr
        self._bar = tqdm(
            total=tally.total, initial=tally.done, desc=tally.name, unit="run", file=out,
            disable=not (out.isatty() if enabled is None else enabled), mininterval=0.2,
            smoothing=0.0, dynamic_ncols=True,
        )  # fmt: skip
        self._bar.set_postfix_str(tally.outcome(), refresh=False)

    def update(self, tally: _Tally) -> None:
        """Show the tally's counts."""
        self._bar.set_postfix_str(tally.outcome(), refresh=False)
        self._bar.update(tally.done - self._bar.n)

    def close(self) -> None:
        """Draw the bar as it ends and leave it."""
        self._bar.refresh()
        self._bar.close()


def _append(stream: io.TextIOBase, row: Mapping[str, Any]) -> None:
    """Append one row to results.jsonl, whole, and flush it."""
    stream.write(json.dumps(row) + "\n")
    stream.flush()


class SweepStopped(ExperimentError):
    """The sweep stopped before its end; every run it finished is in results.jsonl.

    A worker process died, the Dask scheduler went away, or some runs ended without a
    row: run the sweep again to do the rest (the command exits 1).
    """


@dataclass(frozen=True)
class RunFailure:
    """Why a run ended without a row.

    Attributes:
        reason: One line.
        fatal: Every run left fails the same way (the pool or the cluster is gone): stop.
    """

    reason: str
    fatal: bool


class Runner(Protocol):
    """Where a sweep's runs go: the local pool or a Dask cluster."""

    def submit(self, task: RunTask) -> cf.Future[dict[str, Any]]:
        """Start one run; its future is its row."""
        ...

    def failure(self, future: cf.Future[dict[str, Any]]) -> RunFailure:
        """Why a done future that was cancelled or raised has no row."""
        ...

    def interrupt(self, futures: list[cf.Future[dict[str, Any]]]) -> None:
        """Stop on Ctrl-C: drop the runs not started, stop or finish the running ones."""
        ...


class ProcessPoolRunner:
    """Runs in a local pool of spawned worker processes (see :func:`open_pool`).

    Args:
        pool: The pool.
    """

    def __init__(self, pool: cf.ProcessPoolExecutor) -> None:
        self._pool = pool

    def submit(self, task: RunTask) -> cf.Future[dict[str, Any]]:
        """Start one run in the pool.

        Args:
            task: The run.

        Returns:
            Its future: the run's row.
        """
        return self._pool.submit(execute_run, task)

    def failure(self, future: cf.Future[dict[str, Any]]) -> RunFailure:
        """Why a run has no row: a dead worker process breaks the pool, and stops the sweep.

        Args:
            future: A done future of :meth:`submit` that raised.

        Returns:
            The failure.
        """
        exc = future.exception()
        if isinstance(exc, BrokenProcessPool):
            return RunFailure(f"a worker process died ({exc})", fatal=True)
        return RunFailure(_one_line(f"{type(exc).__name__}: {exc}"), fatal=False)

    def interrupt(self, futures: list[cf.Future[dict[str, Any]]]) -> None:
        """Pass Ctrl-C on to the workers (a terminal's Ctrl-C reaches them anyway), wait.

        The executor has no public handle on its processes; without one, the running
        runs are waited for instead.

        Args:
            futures: Every future of :meth:`submit`.
        """
        for future in futures:
            future.cancel()
        processes = getattr(self._pool, "_processes", None) or {}
        for process in list(processes.values()):
            with contextlib.suppress(OSError, ValueError, AttributeError, TypeError):
                os.kill(process.pid, signal.SIGINT)
        self._pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def open_pool(workers: int, mode: SweepMode) -> Iterator[ProcessPoolRunner]:
    """A pool of ``workers`` spawned processes, shut down on leaving.

    Args:
        workers: Worker processes (>= 1).
        mode: The sweep's mode (what the workers import at start).

    Yields:
        Its runner.
    """
    pool = cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(mode,),
    )
    try:
        yield ProcessPoolRunner(pool)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_tasks(
    tasks: Sequence[RunTask],
    results: Path,
    runner: Runner,
    tally: _Tally,
    progress: SweepProgress | None,
) -> tuple[list[dict[str, Any]], list[RunFailure]]:
    """Do the tasks with ``runner``, appending each row to ``results`` as its run ends.

    Only this process writes ``results``, one whole line per run; a run that completes
    twice (a task that a cluster ran again) is written once.

    Returns:
        ``(rows, failures)``: the rows written and the runs that ended without one; the
        loop stops at the first fatal failure (the last of ``failures``).
    """
    rows: list[dict[str, Any]] = []
    failures: list[RunFailure] = []
    futures: dict[cf.Future[dict[str, Any]], RunTask] = {}
    recorded: set[tuple[str, int]] = set()

    def finished(future: cf.Future[dict[str, Any]]) -> bool:
        return future.done() and not future.cancelled() and future.exception() is None

    def record(future: cf.Future[dict[str, Any]], stream: io.TextIOBase) -> None:
        task = futures[future]
        if (task.cell.id, task.seed) in recorded:
            return
        row = future.result()
        _append(stream, row)
        recorded.add((task.cell.id, task.seed))
        rows.append(row)
        tally.add(row)
        if progress is not None:
            progress.update(tally)

    def record_the_rest(stream: io.TextIOBase) -> None:
        for future in futures:  # runs that finished while the loop stopped
            if finished(future):
                record(future, stream)

    with open(results, "a", encoding="utf-8") as stream:
        try:
            for task in tasks:
                futures[runner.submit(task)] = task
            for future in cf.as_completed(futures):
                if finished(future):
                    record(future, stream)
                    continue
                failure = runner.failure(future)
                if failure.fatal:
                    failures.append(failure)
                    break
                task = futures[future]
                where = f"cell {task.cell.id}, seed {task.seed}: "
                failures.append(RunFailure(where + failure.reason, fatal=False))
            record_the_rest(stream)
        except KeyboardInterrupt:
            runner.interrupt(list(futures))
            record_the_rest(stream)
            raise
        finally:
            if progress is not None:
                progress.update(tally)
                progress.close()
    return rows, failures


def _stop_message(failures: Sequence[RunFailure], tally: _Tally, results: Path) -> str:
    """The one line of a sweep that stopped short."""
    left = f"{tally.done} of {tally.total} runs are in {results}: run the sweep again"
    if failures[-1].fatal:
        return f"{failures[-1].reason}; the sweep stopped, {left} to do the rest"
    lost = f"{len(failures)} runs ended without a result ({failures[0].reason})"
    return f"{lost}; {left} to retry them"


def run_sweep(
    sweep: Sweep, out: Path, workers: int, quiet: bool, scheduler: str | None = None
) -> list[dict[str, Any]]:
    """Run a sweep's runs not yet in ``out`` and write its results, table and plots.

    Every cell's config is validated (and the scheduler reached) before anything is
    written. Runs go to a pool of spawned worker processes, or to the Dask cluster of
    ``scheduler``, seed by seed (so a partial sweep covers every cell); each finished
    run is appended to ``out/results.jsonl`` at once, by this process only. At the end
    (also when nothing was left to do, or when the sweep stopped short) results.csv,
    table.csv, table.md and the plots are written from every row in results.jsonl.

    Args:
        sweep: The sweep.
        out: The sweep directory; made if absent. If it holds results of a different
            sweep definition, nothing is run.
        workers: Local worker processes (>= 1); unused with ``scheduler``.
        quiet: No live progress line on stderr.
        scheduler: A Dask scheduler's address, ``tcp://HOST:PORT`` (sim mode only), or
            ``None`` for the local pool.

    Returns:
        The rows of the runs done by this call (not those skipped as already done).

    Raises:
        SweepStopped: A worker process died, the scheduler went away, or some runs ended
            without a row; the outputs hold every run that finished.
        ExperimentError: An invalid cell, a bad ``workers``, a launch-mode sweep with a
            scheduler, a scheduler that cannot be reached, or a directory holding
            another sweep.
        KeyboardInterrupt: On Ctrl-C, once the runs are stopped; every finished run is
            in results.jsonl.
    """
    if scheduler is None and workers < 1:
        raise ExperimentError(f"--workers {workers}: expected an int >= 1")
    if scheduler is not None and sweep.mode != "sim":
        raise ExperimentError(
            f"--scheduler: {sweep.file}: mode {sweep.mode!r} runs write their run "
            'directories on this machine; a cluster takes mode = "sim" sweeps only'
        )
    cells = expand_cells(sweep)
    base_data = validate_sweep(sweep, cells)
    new_rows: list[dict[str, Any]] = []
    failures: list[RunFailure] = []
    with contextlib.ExitStack() as stack:
        cluster = None
        if scheduler is not None:
            from zenform.experiments.sweep.cluster import open_cluster  # distributed takes a second

            cluster = stack.enter_context(open_cluster(scheduler))
        previous = _prepare_out(out, sweep_definition(sweep, base_data), sweep)
        tasks, kept, tally = _plan(sweep, out, cells, base_data, previous)
        if tasks:
            runner = cluster or stack.enter_context(open_pool(min(workers, len(tasks)), sweep.mode))
            progress = None if quiet else SweepProgress(tally)
            new_rows, failures = _run_tasks(tasks, out / RESULTS_NAME, runner, tally, progress)
    # the tables and plots import pandas and matplotlib: here, not in the workers
    from zenform.experiments.sweep.outputs import write_outputs

    write_outputs(sweep, out, cells, [*kept, *new_rows])
    if failures:
        raise SweepStopped(_stop_message(failures, tally, out / RESULTS_NAME))
    return new_rows


def _run_order(sweep: Sweep, cells: Sequence[Cell]) -> list[tuple[int, Cell]]:
    """Every (seed, cell) of the sweep, in the order its runs go (``sweep.order``)."""
    if sweep.order == "cells":
        return [(seed, cell) for cell in cells for seed in sweep.seeds]
    return [(seed, cell) for seed in sweep.seeds for cell in cells]


def _plan(
    sweep: Sweep,
    out: Path,
    cells: Sequence[Cell],
    base_data: Mapping[str, Any],
    previous: Sequence[Mapping[str, Any]],
) -> tuple[list[RunTask], list[dict[str, Any]], _Tally]:
    """The runs left to do, the rows kept from before and the tally counting from them."""
    cell_ids = {cell.id for cell in cells}
    done = {
        (row["cell"], row["seed"])
        for row in previous
        if row["cell"] in cell_ids and row["seed"] in sweep.seeds
    }
    tasks = [
        RunTask(
            cell=cell,
            seed=seed,
            config=build_config(sweep, base_data, cell, seed),
            mode=sweep.mode,
            run_dir=(
                out / RUNS_DIR_NAME / cell.dir_name / f"seed-{seed}"
                if sweep.mode == "launch"
                else None
            ),
        )
        for seed, cell in _run_order(sweep, cells)
        if (cell.id, seed) not in done
    ]
    total = len(cells) * sweep.seed_count
    if done:
        print(
            f"{sweep.name}: {len(done)} of {total} runs already in {out / RESULTS_NAME}; "
            f"skipping them, {len(tasks)} to run"
        )
    kept = _unique_rows(previous, cells, sweep.seeds)
    tally = _Tally(
        name=sweep.name,
        total=total,
        done=len(kept),
        formed=sum(bool(r.get("formed")) for r in kept),
        errors=sum(r.get("error") is not None for r in kept),
    )
    return tasks, kept, tally


def _unique_rows(
    rows: Iterable[Mapping[str, Any]], cells: Sequence[Cell], seeds: range
) -> list[dict[str, Any]]:
    """The first row of each (cell, seed) of the sweep, in cell then seed order."""
    order = {cell.id: i for i, cell in enumerate(cells)}
    first: dict[tuple[str, int], dict[str, Any]] = {}
    for row in rows:
        if row["cell"] in order and row["seed"] in seeds:
            first.setdefault((row["cell"], row["seed"]), dict(row))
    return [first[key] for key in sorted(first, key=lambda k: (order[k[0]], k[1]))]
