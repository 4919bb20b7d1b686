"""A sweep's outputs: its tables (pandas) and its plots, from its results.jsonl rows.

- ``results.csv``: the rows, one a run, in cell and seed order.
- ``table.csv``, ``table.md``: one row per cell (:class:`CellSummary`): runs, formed, the
  success rate with its Wilson 95% interval, the time to form over the formed runs
  (median, mean, max), the runs that lost connectivity, and errors.
- ``<key>.png``: success rate and median time to form against each swept key.

Written by :func:`write_outputs` when a sweep ends, and again by a rerun; the workers
never import this module (pandas and matplotlib are for the tables and plots only).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import pandas as pd

from zenform.experiments.run.rundir import write_atomic
from zenform.experiments.sweep.grid import (
    DODGE,
    LINK,
    MAX_TICKS,
    OUTCOME_FIELDS,
    RESULTS_NAME,
    SERIES_KEY,
    Cell,
    Sweep,
    _unique_rows,
    expand_cells,
    format_value,
    read_results,
)
from zenform.experiments.sweep.stats import wilson_interval

__all__ = [
    "RESULTS_CSV_NAME",
    "TABLE_COLUMNS",
    "TABLE_CSV_NAME",
    "TABLE_MD_NAME",
    "CellSummary",
    "PlotLine",
    "SweepOutputs",
    "aggregate",
    "cell_table",
    "load_summaries",
    "markdown_table",
    "output_paths",
    "plot_key",
    "plot_keys",
    "plot_lines",
    "plot_sweep",
    "results_csv",
    "table_csv",
    "write_outputs",
]

RESULTS_CSV_NAME: Final = "results.csv"
TABLE_CSV_NAME: Final = "table.csv"
TABLE_MD_NAME: Final = "table.md"

# --------------------------------------------------------------------------- tables

TABLE_COLUMNS: Final = (
    "runs",
    "formed",
    "success_rate",
    "wilson_lo",
    "wilson_hi",
    "time_to_form_median",
    "time_to_form_mean",
    "time_to_form_max",
    "disconnected",
    "errors",
)


@dataclass(frozen=True)
class CellSummary:
    """The outcome of one cell over its seeds (a row of table.csv).

    Attributes:
        cell: The cell.
        runs: Runs that did not raise.
        formed: Runs that formed.
        success_rate: ``formed / runs`` (``None`` without runs).
        wilson_lo: Lower end of the Wilson 95 % interval of the success rate.
        wilson_hi: Upper end of it.
        time_to_form_median: Median time to form over the formed runs (s; ``None`` if none).
        time_to_form_mean: Mean of it (s).
        time_to_form_min: Smallest (s).
        time_to_form_max: Largest (s).
        disconnected: Runs whose r-disk graph lost connectivity.
        errors: Runs that raised.
    """

    cell: Cell
    runs: int
    formed: int
    success_rate: float | None
    wilson_lo: float
    wilson_hi: float
    time_to_form_median: float | None
    time_to_form_mean: float | None
    time_to_form_min: float | None
    time_to_form_max: float | None
    disconnected: int
    errors: int


_ROW_FIELDS: Final = ("cell", "formed", "time_to_form", "connected", "error")


def cell_table(cells: Sequence[Cell], rows: Iterable[Mapping[str, Any]]) -> pd.DataFrame:
    """The rows of each cell summarised: one line a cell, indexed by its id.

    In ``cells`` order, with the columns of :class:`CellSummary` but ``cell`` (the times
    NaN without a formed run); the rows of other cells are left out.
    """
    ids = [cell.id for cell in cells]
    runs = pd.DataFrame([{k: row.get(k) for k in _ROW_FIELDS} for row in rows],
                        columns=list(_ROW_FIELDS))  # fmt: skip
    runs = runs[runs["cell"].isin(ids)]
    finished = runs["error"].isna()
    formed = finished & runs["formed"].map(lambda v: v is True)
    times = pd.to_numeric(runs["time_to_form"].where(formed), errors="coerce")
    counts = pd.DataFrame({
        "cell": runs["cell"], "runs": finished, "formed": formed, "time": times,
        "disconnected": finished & runs["connected"].map(lambda v: v is False),
        "errors": ~finished,
    }).groupby("cell")  # fmt: skip
    table = counts[["runs", "formed", "disconnected", "errors"]].sum().reindex(ids, fill_value=0)
    time = counts["time"].agg(["median", "mean", "min", "max"]).reindex(ids)
    table = table.astype(int).join(time.add_prefix("time_to_form_"))
    table["success_rate"] = (table["formed"] / table["runs"]).where(table["runs"] > 0)
    interval = [wilson_interval(f, r) for f, r in zip(table["formed"], table["runs"], strict=True)]
    table["wilson_lo"] = [lo for lo, _ in interval]
    table["wilson_hi"] = [hi for _, hi in interval]
    return table


def _or_none(value: Any) -> Any:
    """A table's value as Python has it: None for a missing one (NaN)."""
    return None if isinstance(value, float) and math.isnan(value) else value


def aggregate(cells: Sequence[Cell], rows: Iterable[Mapping[str, Any]]) -> list[CellSummary]:
    """Summarise the rows of each cell (:func:`cell_table`, as a list).

    Args:
        cells: The cells, in table order.
        rows: results.jsonl rows; those of other cells are ignored.

    Returns:
        One summary per cell, in ``cells`` order (a cell without rows has ``runs = 0``).
    """
    table = cell_table(cells, rows).to_dict("index")  # each column's values as Python's
    return [
        CellSummary(cell=cell, **{k: _or_none(v) for k, v in table[cell.id].items()})
        for cell in cells
    ]


def _or_blank(value: Any, form: str) -> str:
    """A number of a table in ``form``, or blank for a missing one."""
    return "" if _or_none(value) is None else form.format(value)


def _text(frame: pd.DataFrame) -> pd.DataFrame:
    """Each value as a table shows it: blank for none, else :func:`format_value`."""
    return frame.map(lambda v: "" if _or_none(v) is None else format_value(v))


def results_csv(sweep: Sweep, rows: Sequence[Mapping[str, Any]]) -> str:
    """The text of results.csv: one row per run.

    Args:
        sweep: The sweep (its grid keys are columns).
        rows: results.jsonl rows, in the order wanted.

    Returns:
        The CSV text: cell, the grid keys, seed, the outcome fields, wall, error.
    """
    columns = ["cell", *sweep.grid_keys, "seed", *OUTCOME_FIELDS, "wall", "error"]
    records = [{**row.get("values", {}), **row} for row in rows]
    frame = pd.DataFrame(records, columns=columns, dtype=object)  # 0 stays 0 beside 0.1
    return _text(frame).to_csv(index=False, lineterminator="\n")


def _by_cell(sweep: Sweep, summaries: Sequence[CellSummary]) -> pd.DataFrame:
    """The summaries as a frame: a cell's grid values (or its id), then its outcome."""
    keys = sweep.grid_keys
    return pd.DataFrame(
        [
            {"cell": s.cell.id, **dict(s.cell.values), **{k: getattr(s, k) for k in TABLE_COLUMNS}}
            for s in summaries
        ],
        columns=["cell", *keys, *TABLE_COLUMNS],
        dtype=object,  # each value as the grid gives it: 0 stays 0 beside 0.1
    )


def table_csv(sweep: Sweep, summaries: Sequence[CellSummary]) -> str:
    """The text of table.csv: one row per cell.

    Args:
        sweep: The sweep (its grid keys are columns).
        summaries: From :func:`aggregate`.

    Returns:
        The CSV text: cell, the grid keys, then :data:`TABLE_COLUMNS`.
    """
    return _text(_by_cell(sweep, summaries)).to_csv(index=False, lineterminator="\n")


def markdown_table(sweep: Sweep, summaries: Sequence[CellSummary]) -> str:
    """The text of table.md: the success table, to paste into documentation.

    Args:
        sweep: The sweep (its grid keys are columns).
        summaries: From :func:`aggregate`.

    Returns:
        A GitHub-flavoured markdown table, one row per cell, ending in a line break.
    """
    frame = _by_cell(sweep, summaries)
    keys = list(sweep.grid_keys) or ["cell"]
    seconds = ("time_to_form_median", "time_to_form_mean", "time_to_form_max")
    shown = pd.DataFrame({
        **{key: frame[key].map(format_value) for key in keys},
        "runs": frame["runs"], "formed": frame["formed"],
        "success rate": frame["success_rate"].map(lambda r: _or_blank(r, "{:.3f}")),
        "Wilson 95%": [f"[{lo:.3f}, {hi:.3f}]" if runs else ""
                       for lo, hi, runs in zip(frame["wilson_lo"], frame["wilson_hi"],
                                               frame["runs"], strict=True)],
        **{f"t_form {name.rsplit('_', 1)[1]} (s)":
           frame[name].map(lambda t: _or_blank(t, "{:.1f}")) for name in seconds},
        "lost connectivity": frame["disconnected"], "errors": frame["errors"],
    })  # fmt: skip
    align = ["left"] * len(keys) + ["right"] * (len(shown.columns) - len(keys))
    text = shown.to_markdown(index=False, tablefmt="pipe", colalign=align, disable_numparse=True)
    return text + "\n"


# --------------------------------------------------------------------------- plots


def plot_keys(sweep: Sweep) -> list[str]:
    """The grid keys that get a plot: every one but :data:`SERIES_KEY`.

    A grid of only the series key plots it on the x axis.

    Args:
        sweep: The sweep.

    Returns:
        The keys, in grid order.
    """
    keys = [key for key in sweep.grid_keys if key != SERIES_KEY]
    return keys or [key for key in sweep.grid_keys if key == SERIES_KEY]


@dataclass(frozen=True)
class PlotLine:
    """One line of a sweep plot: a series value and/or a combination of other grid keys.

    Attributes:
        label: What the line holds (``key=value, ...``; ``""`` for the only line).
        x: The x positions of its points (the key's values, or their indices when they
            are not all numbers).
        rate: Success rate per point (NaN without runs).
        rate_lo: Lower end of its Wilson 95 % interval.
        rate_hi: Upper end.
        time: Median time to form per point (NaN without formed runs).
        time_lo: Shortest time to form.
        time_hi: Longest.
    """

    label: str
    x: tuple[float, ...]
    rate: tuple[float, ...]
    rate_lo: tuple[float, ...]
    rate_hi: tuple[float, ...]
    time: tuple[float, ...]
    time_lo: tuple[float, ...]
    time_hi: tuple[float, ...]


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _nan_if_none(value: float | None) -> float:
    return math.nan if value is None else float(value)


def plot_lines(
    sweep: Sweep, summaries: Sequence[CellSummary], key: str
) -> tuple[list[PlotLine], list[str] | None]:
    """The lines of the plot of ``key``.

    One line per value of :data:`SERIES_KEY` (if in the grid and not ``key``) times each
    combination of the other grid keys with more than one value.

    Args:
        sweep: The sweep.
        summaries: From :func:`aggregate`, one per cell.
        key: The grid key on the x axis.

    Returns:
        ``(lines, tick_labels)``: ``tick_labels`` is ``None`` when the key's values are all
        numbers (they are the x positions), else the labels of positions 0, 1, ....
    """
    grid = dict(sweep.grid)
    x_values = grid[key]
    # linked keys (a+b) are drawn against the first one's values
    firsts = [v[0] for v in x_values] if LINK in key else list(x_values)
    numeric = all(_is_number(v) for v in firsts)
    positions = [float(v) for v in firsts] if numeric else [float(i) for i in range(len(x_values))]
    line_keys = [SERIES_KEY] if SERIES_KEY in grid and key != SERIES_KEY else []
    line_keys += [k for k in sweep.grid_keys if k not in (key, SERIES_KEY) and len(grid[k]) > 1]
    by_values = {tuple(s.cell.values): s for s in summaries}
    lines = []
    for combo in itertools.product(*(grid[k] for k in line_keys)):
        chosen = dict(zip(line_keys, combo, strict=True))
        found = []
        for x_value in x_values:
            wanted = {**chosen, key: x_value}
            matches = [
                s
                for values, s in by_values.items()
                if all(dict(values)[k] == v for k, v in wanted.items())
            ]
            found.append(matches[0] if matches else None)
        label = ", ".join(f"{k}={format_value(v)}" for k, v in chosen.items())
        lines.append(
            PlotLine(
                label=label,
                x=tuple(positions),
                rate=tuple(_nan_if_none(s.success_rate if s else None) for s in found),
                rate_lo=tuple(s.wilson_lo if s and s.runs else math.nan for s in found),
                rate_hi=tuple(s.wilson_hi if s and s.runs else math.nan for s in found),
                time=tuple(_nan_if_none(s.time_to_form_median if s else None) for s in found),
                time_lo=tuple(_nan_if_none(s.time_to_form_min if s else None) for s in found),
                time_hi=tuple(_nan_if_none(s.time_to_form_max if s else None) for s in found),
            )
        )
    return lines, None if numeric else [format_value(v) for v in x_values]


def _error_bars(
    centre: Sequence[float], lo: Sequence[float], hi: Sequence[float]
) -> list[list[float]]:
    """Matplotlib's ``yerr`` (distances below and above) of intervals around ``centre``."""
    below = [c - a if math.isfinite(c) else math.nan for c, a in zip(centre, lo, strict=True)]
    above = [b - c if math.isfinite(c) else math.nan for c, b in zip(centre, hi, strict=True)]
    return [below, above]


def plot_key(sweep: Sweep, summaries: Sequence[CellSummary], key: str, path: Path) -> Path:
    """Draw the plot of ``key``: success rate and time to form against its values.

    Args:
        sweep: The sweep.
        summaries: From :func:`aggregate`.
        key: The grid key on the x axis.
        path: The PNG to write.

    Returns:
        ``path``.
    """
    from matplotlib.figure import Figure  # no pyplot: no global state, no window

    lines, ticks = plot_lines(sweep, summaries, key)
    fig = Figure(figsize=(11.0, 4.2), layout="constrained")
    rate_ax, time_ax = fig.subplots(1, 2)
    positions = lines[0].x if lines else ()
    span = (max(positions) - min(positions)) if ticks is None and len(positions) > 1 else 1.0
    # Lines side by side, a little apart, so that equal points and bars stay visible.
    spread = DODGE * span if len(lines) > 1 else 0.0
    for i, line in enumerate(lines):
        shift = spread * (i - (len(lines) - 1) / 2)
        x = [v + shift for v in line.x]
        label = line.label or None
        rate_ax.errorbar(
            x,
            line.rate,
            yerr=_error_bars(line.rate, line.rate_lo, line.rate_hi),
            marker="o",
            capsize=4,
            label=label,
        )
        time_ax.errorbar(
            x,
            line.time,
            yerr=_error_bars(line.time, line.time_lo, line.time_hi),
            marker="o",
            capsize=4,
            label=label,
        )
    first, *linked = key.split(LINK)
    for ax in (rate_ax, time_ax):
        ax.set_xlabel(f"{first} (with {', '.join(linked)})" if linked else key)
        ax.grid(True, alpha=0.3)
        if ticks is not None:
            ax.set_xticks(range(len(ticks)), ticks)
        elif len(positions) <= MAX_TICKS:
            values = dict(sweep.grid)[key]
            firsts = [v[0] for v in values] if LINK in key else values
            ax.set_xticks(positions, [format_value(v) for v in firsts])
    if any(line.label for line in lines):  # the colours are the same in both panels
        rate_ax.legend(fontsize="small")
    rate_ax.set_ylim(-0.03, 1.03)
    rate_ax.set_ylabel("success rate (Wilson 95%)")
    rate_ax.set_title(f"success rate (Wilson 95%) vs {key}")
    time_ax.set_ylabel("time to form (s): median, bars min-max")
    time_ax.set_title(f"time to form (s) of the formed runs vs {key}")
    fig.suptitle(f"sweep {sweep.name}: {sweep.seed_count} seeds per point ({sweep.mode})")
    fig.savefig(path, dpi=110)
    return path


def plot_sweep(sweep: Sweep, summaries: Sequence[CellSummary], out: Path) -> list[Path]:
    """Draw one PNG per key of :func:`plot_keys` into ``out``.

    Args:
        sweep: The sweep.
        summaries: From :func:`aggregate`.
        out: The sweep directory.

    Returns:
        The PNGs written.
    """
    return [plot_key(sweep, summaries, key, path) for key, path in _plot_paths(sweep, out)]


def _plot_paths(sweep: Sweep, out: Path) -> list[tuple[str, Path]]:
    return [(key, out / f"{key.replace('/', '_')}.png") for key in plot_keys(sweep)]


# --------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class SweepOutputs:
    """The files a sweep writes at its end.

    Attributes:
        results_csv: One row per run.
        table_csv: One row per cell.
        table_md: The same as a markdown table.
        plots: One PNG per plotted key.
    """

    results_csv: Path
    table_csv: Path
    table_md: Path
    plots: tuple[Path, ...]


def output_paths(sweep: Sweep, out: Path) -> SweepOutputs:
    """Where :func:`write_outputs` writes a sweep's files.

    Args:
        sweep: The sweep.
        out: The sweep directory.

    Returns:
        The paths.
    """
    return SweepOutputs(
        results_csv=out / RESULTS_CSV_NAME,
        table_csv=out / TABLE_CSV_NAME,
        table_md=out / TABLE_MD_NAME,
        plots=tuple(path for _, path in _plot_paths(sweep, out)),
    )


def write_outputs(
    sweep: Sweep, out: Path, cells: Sequence[Cell], rows: Sequence[Mapping[str, Any]]
) -> SweepOutputs:
    """Write results.csv, table.csv, table.md and the plots of a sweep's rows.

    Args:
        sweep: The sweep.
        out: The sweep directory.
        cells: The sweep's cells.
        rows: Its results.jsonl rows.

    Returns:
        The paths written.
    """
    ordered = _unique_rows(rows, cells, sweep.seeds)
    summaries = aggregate(cells, ordered)
    paths = output_paths(sweep, out)
    write_atomic(paths.results_csv, results_csv(sweep, ordered))
    write_atomic(paths.table_csv, table_csv(sweep, summaries))
    write_atomic(paths.table_md, markdown_table(sweep, summaries))
    plot_sweep(sweep, summaries, out)
    return paths


def load_summaries(sweep: Sweep, out: Path) -> list[CellSummary]:
    """Summarise the rows of ``out/results.jsonl``, one summary per cell of ``sweep``.

    Args:
        sweep: The sweep.
        out: Its sweep directory.

    Returns:
        From :func:`aggregate`.
    """
    cells = expand_cells(sweep)
    return aggregate(cells, _unique_rows(read_results(out / RESULTS_NAME), cells, sweep.seeds))
