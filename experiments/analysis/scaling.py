"""The law at swarm scale: tables and figures of the `scale-*` sweeps (docs/scaling.md).

Reads the results of sweeps of `experiments/sweeps/scale-*.toml` (any that ran, each
its own `--out` directory), groups their runs by curve and n, and
writes per cell: the formed rate with its Wilson 95% interval, the runs that lost
connectivity, the runs capped at `run.duration`, the time to form (median and
quartiles over the formed runs) and the median time in each phase of `world.phases`
over the formed runs; per curve, the exponent b of time to form ≈ a·n^b, and of each
phase, fitted by least squares on log-log cell medians, with a 95% percentile interval
from a bootstrap over seeds (each resample draws every cell's runs with replacement).

A curve is named by its sweep directory, less a ``-n<N>`` suffix (a sweep of one cell of
another curve, e.g. with fewer seeds) or ``-n<N>-s<S>`` (more seeds of that cell, from
seed S on): ``scale-paper``, ``scale-paper-n200``, ``scale-paper-n1000`` and
``scale-paper-n1000-s10`` are one curve.

A run that did not form counts as infinitely long in the median the fit uses (it is
censored at the cap: it may have formed later, or never); a cell where half or more
did not form has no finite median and is left out of the fit, and said so. The phases
are fitted over the same cells (their medians over the formed runs).

Usage::

    python -m zenform.experiments.analysis.scaling runs/scale/* [--md docs/scaling-tables.md]
        [--figures docs/figures] [--boot 2000]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import matplotlib

matplotlib.use("Agg")  # headless: files only

import matplotlib.pyplot as plt
import numpy as np

from zenform.experiments.run.config import RunConfig
from zenform.experiments.sweep.grid import DEFINITION_NAME, RESULTS_NAME, read_results
from zenform.experiments.sweep.stats import wilson_interval
from zenform.world.phases import MILESTONES, PHASES, phase_durations

BOOTSTRAP_SEED: Final = 2026
BOOTSTRAP_RESAMPLES: Final = 2000
FIT_MIN_CELLS: Final = 2  # cells with a finite median needed for a fit
LINK: Final = "+"
TIME_TO_FORM: Final = "time to form"
CELL_SUFFIX: Final = re.compile(r"-n[0-9]+(-s[0-9]+)?$")  # one cell (more seeds) of a curve


@dataclass(frozen=True)
class Run:
    """One run of a scale sweep, as the analysis needs it.

    Attributes:
        curve: the curve's name (its sweep directory's, less ``-n<N>`` or ``-n<N>-s<S>``).
        variant: the robot's variant.
        loss: the loss rate (0: the fault-free, synchronous runs).
        n: robots.
        seed: the run's seed.
        formed: whether it formed within the cap.
        capped: it stopped at `run.duration` without forming.
        cap: its `run.duration`, s: a run not formed by then is censored there.
        connected: whether the r-disk graph stayed connected.
        time_to_form: s, or None.
        phases: the time in each phase of `world.phases.PHASES`, s (None: not reached).
    """

    curve: str
    variant: str
    loss: float
    n: int
    seed: int
    formed: bool
    capped: bool
    cap: float
    connected: bool
    time_to_form: float | None
    phases: Mapping[str, float | None]


def _setting(definition: Mapping[str, Any], values: Mapping[str, Any], key: str) -> Any:
    """The value of dotted `key` in a run: its grid cell, else the sweep's [set], else base."""
    for grid_key, value in values.items():
        keys = grid_key.split(LINK)
        if key in keys:
            return value[keys.index(key)] if len(keys) > 1 else value
    for set_key, value in definition.get("set", []):
        if set_key == key:
            return value
    section, _, leaf = key.partition(".")
    return definition["base_config"].get(section, {}).get(leaf)


def read_runs(directory: Path) -> list[Run]:
    """The runs of one sweep directory (rows that raised are left out)."""
    definition = json.loads((directory / DEFINITION_NAME).read_text())["definition"]
    runs = []
    for row in read_results(directory / RESULTS_NAME):
        if row.get("error") is not None:
            continue
        values = row["values"]
        variant = str(_setting(definition, values, "agent.variant") or "robust")
        loss = float(_setting(definition, values, "faults.loss") or 0.0)
        milestones = {m: row.get(m) for m in MILESTONES}
        runs.append(
            Run(
                curve=CELL_SUFFIX.sub("", directory.name),
                variant=variant,
                loss=loss,
                n=int(_setting(definition, values, "swarm.n")),
                seed=int(row["seed"]),
                formed=bool(row["formed"]),
                capped=not row["formed"] and row["stop_reason"] == "duration",
                cap=float(_setting(definition, values, "run.duration") or RunConfig().duration),
                connected=bool(row["connected"]),
                time_to_form=row["time_to_form"],
                phases=phase_durations(milestones, row["time_to_form"]),
            )
        )
    return runs


def censored_median(runs: Sequence[Run]) -> float:
    """Median time to form, a run not formed counting as infinitely long."""
    times = [r.time_to_form if r.formed and r.time_to_form is not None else math.inf for r in runs]
    return float(np.median(times)) if times else math.nan


def phase_median(runs: Sequence[Run], phase: str) -> float:
    """Median time in `phase` over the formed runs (nan if none)."""
    times = [t for r in runs if r.formed and (t := r.phases[phase]) is not None]
    return float(np.median(times)) if times else math.nan


def fit_exponent(ns: Sequence[int], times: Sequence[float]) -> float:
    """B of times ≈ a·n^b by least squares in log-log (finite, positive points only)."""
    points = [(n, t) for n, t in zip(ns, times, strict=True) if math.isfinite(t) and t > 0]
    if len(points) < FIT_MIN_CELLS:
        return math.nan
    x = np.log([p[0] for p in points])
    y = np.log([p[1] for p in points])
    return float(np.polyfit(x, y, 1)[0])


@dataclass(frozen=True)
class Fit:
    """An exponent with its bootstrap interval.

    Attributes:
        exponent: b fitted to the cell medians.
        lo: 2.5th percentile of the bootstrap.
        hi: 97.5th percentile of the bootstrap.
        ns: the n of the cells fitted.
    """

    exponent: float
    lo: float
    hi: float
    ns: tuple[int, ...]


def fit_curve(
    cells: Mapping[int, Sequence[Run]],
    statistic: Any,
    resamples: int,
    rng: np.random.Generator,
) -> Fit:
    """The exponent of `statistic(runs)` against n, with a bootstrap over seeds."""
    ns = sorted(cells)
    medians = [statistic(cells[n]) for n in ns]
    fitted = tuple(n for n, m in zip(ns, medians, strict=True) if math.isfinite(m) and m > 0)
    exponent = fit_exponent(ns, medians)
    if math.isnan(exponent):
        return Fit(math.nan, math.nan, math.nan, fitted)
    boot = []
    for _ in range(resamples):
        sample = []
        for n in fitted:
            runs = cells[n]
            sample.append(statistic([runs[i] for i in rng.integers(0, len(runs), len(runs))]))
        b = fit_exponent(fitted, sample)
        if not math.isnan(b):
            boot.append(b)
    lo, hi = np.percentile(boot, [2.5, 97.5]) if boot else (math.nan, math.nan)
    return Fit(exponent, float(lo), float(hi), fitted)


def _seconds(value: float) -> str:
    if math.isnan(value):
        return "—"
    if math.isinf(value):
        return "∞"
    return f"{value:,.0f}" if value >= 100 else f"{value:.1f}"


def curve_name(curve: str, runs: Sequence[Run]) -> str:
    """A curve's label: its name, variant and loss."""
    variant, loss = runs[0].variant, runs[0].loss
    condition = "fault-free, lockstep" if loss == 0 else f"{loss:.0%} loss, events"
    return f"{curve} ({variant}, {condition})"


def _first(cells: Mapping[int, Sequence[Run]]) -> Sequence[Run]:
    return next(iter(cells.values()))


def caps(runs: Sequence[Run]) -> str:
    """The caps of a cell's runs, s, largest first (one unless joined from several files)."""
    return " / ".join(_seconds(c) for c in sorted({r.cap for r in runs}, reverse=True))


def cell_table(curves: Mapping[str, Mapping[int, Sequence[Run]]]) -> str:
    """The markdown table of every cell."""
    lines = [
        "| curve | n | runs | formed [Wilson 95%] | lost connectivity (formed anyway) "
        "| capped (at s) | time to form: median (quartiles, max) | " + " | ".join(PHASES) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(PHASES),
    ]
    for curve, cells in curves.items():
        for n in sorted(cells):
            runs = cells[n]
            formed = [r for r in runs if r.formed]
            lo, hi = wilson_interval(len(formed), len(runs))
            lost = [r for r in runs if not r.connected]
            times = sorted(r.time_to_form for r in formed if r.time_to_form is not None)
            if times:
                q1, q3 = np.percentile(times, [25, 75])
                spread = f"{_seconds(statistics.median(times))} ({_seconds(q1)}–{_seconds(q3)}, "
                spread += f"{_seconds(times[-1])})"
            else:
                spread = "—"
            phases = " | ".join(_seconds(phase_median(runs, p)) for p in PHASES)
            lines.append(
                f"| {curve_name(curve, runs)} | {n} | {len(runs)} | {len(formed)}/{len(runs)} "
                f"[{lo:.2f}, {hi:.2f}] | {len(lost)} ({sum(r.formed for r in lost)}) "
                f"| {sum(r.capped for r in runs)} ({caps(runs)}) | {spread} | {phases} |"
            )
    return "\n".join(lines)


def local_slopes(cells: Mapping[int, Sequence[Run]], statistic: Any, ns: Sequence[int]) -> str:
    """The log-log slopes of `statistic(runs)` between consecutive cells of `ns`."""
    points = [(n, statistic(cells[n])) for n in ns]
    points = [(n, m) for n, m in points if math.isfinite(m) and m > 0]
    return ", ".join(
        f"{a}→{b}: {math.log(tb / ta) / math.log(b / a):.2f}"
        for (a, ta), (b, tb) in itertools.pairwise(points)
    )


def fits_table(
    curves: Mapping[str, Mapping[int, Sequence[Run]]], fits: Mapping[str, Mapping[str, Fit]]
) -> str:
    """The markdown table of the fitted exponents."""
    lines = [
        "| curve | quantity | exponent b (95% bootstrap) | cells fitted (n) "
        "| local slopes between them |",
        "|---|---|---|---|---|",
    ]
    for curve, by_quantity in fits.items():
        for quantity, fit in by_quantity.items():
            value = (
                "—" if math.isnan(fit.exponent) else
                f"{fit.exponent:.2f} [{fit.lo:.2f}, {fit.hi:.2f}]"
            )  # fmt: skip
            ns = ", ".join(str(n) for n in fit.ns) or "none"
            name = curve_name(curve, _first(curves[curve]))
            statistic = (
                censored_median if quantity == TIME_TO_FORM
                else lambda rs, p=quantity: phase_median(rs, p)
            )  # fmt: skip
            slopes = local_slopes(curves[curve], statistic, fit.ns)
            lines.append(f"| {name} | {quantity} | {value} | {ns} | {slopes} |")
    return "\n".join(lines)


def group(runs: Sequence[Run]) -> dict[str, dict[int, list[Run]]]:
    """Runs by curve (fault-free first, then by name), then n."""
    curves: dict[str, dict[int, list[Run]]] = {}
    for run in sorted(runs, key=lambda r: (r.loss, r.curve, r.n, r.seed)):
        curves.setdefault(run.curve, {}).setdefault(run.n, []).append(run)
    return curves


def censored_cells(cells: Mapping[int, Sequence[Run]]) -> list[tuple[int, float]]:
    """(n, cap) of the cells with no finite median: half or more not formed by the cap.

    The figure draws them at their (largest) cap: the median is beyond it.
    """
    return [
        (n, max(r.cap for r in cells[n]))
        for n in sorted(cells)
        if not math.isfinite(censored_median(cells[n]))
    ]


def plot_time_to_form(
    curves: Mapping[str, Mapping[int, Sequence[Run]]],
    fits: Mapping[str, Mapping[str, Fit]],
    path: Path,
) -> None:
    """Log-log time to form against n: cell medians, quartile bars, the fitted lines."""
    fig, ax = plt.subplots(figsize=(7, 5))
    for curve, cells in curves.items():
        ns, meds, lows, highs = [], [], [], []
        for n in sorted(cells):
            times = [r.time_to_form for r in cells[n] if r.formed and r.time_to_form]
            m = censored_median(cells[n])
            if not times or not math.isfinite(m):
                continue
            q1, q3 = np.percentile(times, [25, 75])
            ns.append(n)
            meds.append(m)
            lows.append(max(m - q1, 0.0))
            highs.append(max(q3 - m, 0.0))
        censored = censored_cells(cells)
        if not ns and not censored:
            continue
        fit = fits[curve][TIME_TO_FORM]
        label = curve_name(curve, _first(cells))
        if not math.isnan(fit.exponent):
            label += f": b = {fit.exponent:.2f} [{fit.lo:.2f}, {fit.hi:.2f}]"
        colour = None
        if ns:
            line = ax.errorbar(ns, meds, yerr=[lows, highs], marker="o", capsize=3, label=label)
            colour = line[0].get_color()
        if censored:
            marks = ax.plot(
                *zip(*censored, strict=True), "^", markerfacecolor="none", markersize=9,
                color=colour, linestyle="none",
                label=f"{curve}: median not formed by the cap (drawn at it)",
            )  # fmt: skip
            colour = marks[0].get_color()
        if not math.isnan(fit.exponent):
            x = np.log(ns)
            intercept = float(np.mean(np.log(meds) - fit.exponent * x))
            grid = np.linspace(x.min(), x.max(), 20)
            ax.plot(np.exp(grid), np.exp(intercept + fit.exponent * grid), "--",
                    color=colour, alpha=0.6)  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("robots n (constant density 0.37 /m²)")
    ax.set_ylabel("time to form, s (median, quartiles; △: censored at the cap)")
    ax.set_title("Time to form against n (fitted exponent, 95% bootstrap interval)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_phases(curves: Mapping[str, Mapping[int, Sequence[Run]]], path: Path) -> None:
    """Log-log median time in each phase against n, a panel per curve with a finite median."""
    drawn = {
        curve: cells
        for curve, cells in curves.items()
        if any(math.isfinite(censored_median(runs)) for runs in cells.values())
    }
    curves = drawn or curves  # no finite median anywhere: empty panels, still a file
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 4.5), squeeze=False)
    colours = dict(zip(PHASES, plt.get_cmap("tab10")(range(len(PHASES))), strict=True))
    for ax, (curve, cells) in zip(axes[0], curves.items(), strict=True):
        ns = [n for n in sorted(cells) if math.isfinite(censored_median(cells[n]))]
        for phase in PHASES:
            meds = [phase_median(cells[n], phase) for n in ns]
            points = [(n, m) for n, m in zip(ns, meds, strict=True) if math.isfinite(m) and m > 0]
            if points:
                ax.plot(*zip(*points, strict=True), marker="o", label=phase, color=colours[phase])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(curve_name(curve, _first(cells)), fontsize=9)
        ax.set_xlabel("robots n")
        ax.set_ylabel("median time in phase, s (formed runs; cells mostly formed)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def analyse(
    directories: Sequence[Path], resamples: int, min_n: int = 0
) -> tuple[dict[str, dict[int, list[Run]]], dict[str, dict[str, Fit]]]:
    """Every run of `directories` with n >= `min_n` by curve and n, and each curve's fits."""
    runs = [run for d in directories for run in read_runs(d) if run.n >= min_n]
    curves = group(runs)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    fits: dict[str, dict[str, Fit]] = {}
    for curve, cells in curves.items():
        total = fit_curve(cells, censored_median, resamples, rng)
        fits[curve] = {TIME_TO_FORM: total}
        mostly_formed = {n: cells[n] for n in total.ns}  # the phases of the same cells
        for phase in PHASES:
            fits[curve][phase] = fit_curve(
                mostly_formed, lambda rs, p=phase: phase_median(rs, p), resamples, rng
            )
    return curves, fits


def main(argv: Sequence[str] | None = None) -> int:
    """Print (or write) the tables and draw the figures of the scale sweeps."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("dirs", nargs="+", type=Path, help="sweep output directories")
    parser.add_argument("--md", type=Path, help="write the tables here too")
    parser.add_argument("--figures", type=Path, help="draw scaling-*.png into this directory")
    parser.add_argument("--boot", type=int, default=BOOTSTRAP_RESAMPLES, help="resamples")
    parser.add_argument("--min-n", type=int, default=0, help="leave out the cells below this n")
    args = parser.parse_args(argv)
    directories = [d for d in args.dirs if (d / DEFINITION_NAME).exists()]
    curves, fits = analyse(directories, args.boot, args.min_n)
    tables = [cell_table(curves), fits_table(curves, fits)]
    text = f"### Cells\n\n{tables[0]}\n\n### Fitted exponents\n\n{tables[1]}\n"
    print(text)
    if args.md is not None:
        args.md.write_text(text)
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
        plot_time_to_form(curves, fits, args.figures / "scaling-time.png")
        plot_phases(curves, args.figures / "scaling-phases.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
