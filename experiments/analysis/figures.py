"""The figures of a run (and of a sweep), shared by the notebook and `zenform report`.

Every function takes what `experiments.analysis.runs` loads and returns a matplotlib Figure
(the caller shows or saves it and closes it). Conventions, the same in every figure:

- robot i is drawn in `robot_colours(n)[i]` (experiments.run.plots), in every figure;
- initial positions are triangles, final positions dots, the fitted lattice rings (as
  in trajectories.png);
- time is simulated time in seconds; positions in metres; angles in radians;
- the start of stage two (first robot), all robots in stage two, and the moment the
  formation first met Definition 2.1 are the same dashed / dotted / solid vertical
  lines wherever time is the x axis;
- a panel whose data the run does not have says "no data in this run" and why.
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import matplotlib

matplotlib.use("Agg")  # headless: files only, never a window

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.animation import FFMpegWriter
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image

from zenform.experiments.analysis.runs import (
    Run,
    StageTimes,
    consensus_K,
    final_fit,
    final_rows,
    link_loss,
    message_counts,
    stage_times,
    success_table,
    sweep_parameter,
)
from zenform.experiments.run.plots import draw_sites, robot_colours
from zenform.world.formation import FORMED_TOLERANCE, formation_error

DPI = 120  # dots per inch of the PNG files
WIDTH_IN = 7.5  # in: a figure as wide as a two-column paper page
MAX_ROBOT_LEGEND = 20  # robots beyond this get no legend entries (their colour still holds)
MAX_FIT_ROBOTS = 60  # error-from-poses curve only up to this many robots (fits are O(n^3))
MAX_LABELLED_ROBOTS = 40  # robots beyond this get no ID labels (they would cover each other)
MAX_TRAILED_ROBOTS = 200  # robots beyond this get no trails in the animation
MANY_ROBOTS = 60  # beyond this, per-robot time series become percentile bands
SAMPLED_ROBOTS = 8  # robots still drawn one by one over the bands (evenly spaced ids)
BAND_PERCENTILES = (5.0, 95.0)  # the inner band; the outer one is min to max
MARKER_ROBOTS = 40  # up to this many robots markers keep their full size
PATH_POINTS = 400  # pose samples per robot path at most (the paths are subsampled)
MAX_ROW_LABELS = 12  # rows up to which each row gets a tick and its robot count
TIMING_BINS = 200  # time bins of the timing bands of many agents
MAX_METRIC_DOTS = 300  # metric evaluations drawn as dots up to this many, as a line beyond
ERROR_SAMPLES = 200  # pose samples the error-from-poses curve is evaluated at, at most
SPREAD_FLOOR = 1e-16  # rad: a disagreement of 0 is drawn at this height on the log scale
ROW_OFFSET = 0.3  # spread (in rows) of the robots' xi lines so that coincident rows show
MAX_LOSS_MATRIX = 60  # robots up to which per-link loss is a sender x receiver matrix
DELAY_BINS = 40
ANIMATION_FRAMES = 150  # frames of the animation at most (the poses are subsampled)
ANIMATION_FPS = 15  # frames per second of the animation
ANIMATION_TRAIL_S = 4.0  # s of path drawn behind each robot in the animation
ANIMATION_DPI = 80
GIF_COLOURS = 255  # colours of the animation's shared palette
ANIMATION_SIZE_IN = 6.0
LABEL_FONT = 7  # pt, robot ID labels
FOLDING_AT = 0.65  # snapshot (c): this far from the line (b) to formed (d), in time
MARGIN_M = 0.8  # m around the robots in position plots
NO_DATA = "no data in this run"
NO_DATA_WRAP = 38  # characters per line of a no-data note
STAGE_TWO = 2  # the `stage` value of stage two

STAGE_LINE_STYLES = {
    "first_stage_two": ("tab:orange", "--", "stage two starts"),
    "all_stage_two": ("tab:orange", ":", "all robots in stage two"),
    "formed": ("tab:green", "-", "formed (Definition 2.1)"),
}


# --------------------------------------------------------------------------- helpers


def _new(rows: int = 1, cols: int = 1, height: float = 4.5, **kw: Any) -> tuple[Figure, Any]:
    fig, axes = plt.subplots(rows, cols, figsize=(WIDTH_IN, height), dpi=DPI, **kw)
    return fig, axes


def _no_data(ax: Axes, why: str = "") -> None:
    text = NO_DATA + ("\n" + textwrap.fill(f"({why})", NO_DATA_WRAP) if why else "")
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _ids(run: Run) -> np.ndarray:
    """(n,) each robot's final ID N (0 = never counted)."""
    N = run.agents.final("N")
    if N is None:
        return np.zeros(run.n, dtype=int)
    return np.nan_to_num(N, nan=0.0).astype(int)


def _robot_legend(fig: Figure, run: Run) -> None:
    """A legend of the robots' colours, at the right of the figure (n <= MAX_ROBOT_LEGEND)."""
    if run.n > MAX_ROBOT_LEGEND or run.n == 0:
        return
    colours, ids = robot_colours(run.n), _ids(run)
    handles = [
        Line2D([], [], color=colours[i], lw=2, label=f"robot {i}" + _id_suffix(ids[i]))
        for i in range(run.n)
    ]
    fig.legend(
        handles=handles,
        loc="center right",
        fontsize=7,
        title="robot (final ID)",
        title_fontsize=7,
        frameon=False,
    )


def _id_suffix(N: int) -> str:
    return f" (N={N})" if N > 0 else ""


def _mark_stages(ax: Axes, times: StageTimes, label: bool = False) -> None:
    for key, (colour, style, text) in STAGE_LINE_STYLES.items():
        t = getattr(times, key)
        if t is not None:
            ax.axvline(t, color=colour, ls=style, lw=1.0, label=text if label else None)


def _set_limits(ax: Axes, points: np.ndarray) -> None:
    pts = points.reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return
    lo, hi = pts.min(axis=0) - MARGIN_M, pts.max(axis=0) + MARGIN_M
    ax.update_datalim(np.array([lo, hi]))
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")


def _title(run: Run) -> str:
    K = consensus_K(run)
    rows = final_rows(run)
    text = f"{run.name} ({run.mode}): n = {run.n}"
    if K is not None:
        text += f", K̄ = {K}"
    if rows:
        text += ", rows " + _rows_text(rows)
    return text


def _rows_text(rows: list[int], sep: str = "-") -> str:
    """Robots per row, "6-6-2"; beyond MAX_ROW_LABELS rows, runs of equal rows counted."""
    if len(rows) <= MAX_ROW_LABELS:
        return sep.join(str(r) for r in rows)
    runs: list[list[int]] = []
    for r in rows:
        if runs and runs[-1][0] == r:
            runs[-1][1] += 1
        else:
            runs.append([r, 1])
    return ", ".join(f"{count} × {r}" if count > 1 else str(r) for r, count in runs)


def _label_ids(ax: Axes, xy: np.ndarray, ids: np.ndarray, colours: np.ndarray) -> None:
    if len(xy) > MAX_LABELLED_ROBOTS:
        return
    for (x, y), N, c in zip(xy, ids, colours, strict=True):
        if N > 0:
            ax.annotate(
                str(N),
                (x, y),
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=LABEL_FONT,
                color="k",
                bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": c, "lw": 0.6, "alpha": 0.8},
                zorder=6,
            )


def _robots(ax: Axes, xy: np.ndarray, colours: np.ndarray, marker: str, size: float) -> None:
    ax.scatter(
        xy[:, 0],
        xy[:, 1],
        marker=marker,
        s=size,
        c=colours,
        edgecolors="k",
        linewidths=_width(len(xy), 0.5),
        zorder=4,
    )


def _area(n: int, size: float) -> float:
    """A marker's area (pt²) for n robots: full size up to MARKER_ROBOTS, then ~ 1/√n."""
    return size * min(1.0, (MARKER_ROBOTS / max(n, 1)) ** 0.5)


def _width(n: int, width: float) -> float:
    """A robot path's line width (pt) for n robots: thinner as they crowd."""
    return width * min(1.0, (MARKER_ROBOTS / max(n, 1)) ** 0.5)


def _paths(ax: Axes, xy: np.ndarray, colours: np.ndarray, width: float, alpha: float) -> None:
    """Every robot's path through the samples xy (F, n, 2), as one collection."""
    if len(xy) < 2:
        return
    keep = np.unique(np.linspace(0, len(xy) - 1, min(len(xy), PATH_POINTS)).round().astype(int))
    segments = np.swapaxes(xy[keep], 0, 1)  # (n, F', 2)
    ax.add_collection(
        LineCollection(
            segments, colors=colours, linewidths=_width(len(colours), width), alpha=alpha
        )
    )


def _per_robot(
    ax: Axes,
    t: np.ndarray,
    values: np.ndarray,
    colours: np.ndarray,
    steps: bool = False,
    legend: bool = True,
) -> None:
    """Each robot's value over time; beyond MANY_ROBOTS, bands and a sample of robots.

    The bands are the 5-95 % and the min-max range over the robots at each time, the
    median a black line, and SAMPLED_ROBOTS robots (evenly spaced ids) keep their lines.
    """
    style = "steps-post" if steps else "default"
    n = values.shape[1]
    if n <= MANY_ROBOTS:
        for i in range(n):
            ax.plot(t, values[:, i], color=colours[i], lw=0.9, drawstyle=style)
        return
    step: Literal["post"] | None = "post" if steps else None
    low, high = np.nanpercentile(values, BAND_PERCENTILES, axis=1)
    ax.fill_between(t, np.nanmin(values, axis=1), np.nanmax(values, axis=1), step=step,
                    color="0.88", lw=0, label="min to max over the robots")  # fmt: skip
    ax.fill_between(t, low, high, step=step, color="0.7", lw=0,
                    label=f"{BAND_PERCENTILES[0]:g} to {BAND_PERCENTILES[1]:g} %")  # fmt: skip
    for i in np.linspace(0, n - 1, SAMPLED_ROBOTS).round().astype(int):
        ax.plot(t, values[:, i], color=colours[i], lw=0.7, drawstyle=style)
    ax.plot(t, np.nanmedian(values, axis=1), color="k", lw=1.0, drawstyle=style, label="median")
    if legend:
        ax.legend(loc="upper right", fontsize=6, title=f"{n:,} robots, {SAMPLED_ROBOTS} drawn",
                  title_fontsize=6)  # fmt: skip


def _marker_legend(ax: Axes, entries: list[tuple[str, str, bool]]) -> None:
    """Legend of marker kinds (marker, label, hollow), drawn in neutral grey."""
    handles = [
        Line2D([], [], ls="", marker=m, ms=7, mfc="none" if hollow else "0.6", mec="0.3", label=t)
        for m, t, hollow in entries
    ]
    ax.legend(handles=handles, loc="best", fontsize=7)


# --------------------------------------------------------------------------- positions


def trajectories(run: Run) -> Figure:
    """Paths of every robot, like the paper's Fig. 2/3, with the line and the lattice.

    Initial positions are triangles, final ones dots labelled with the robot's ID N,
    the line at the start of stage two hollow squares, the fitted lattice grey rings.
    """
    fig, ax = _new(height=6.5)
    if not len(run.poses):
        _no_data(ax, "no pose records")
        return fig
    xy, colours, times = run.poses.xy, robot_colours(run.n), stage_times(run)
    if run.n <= MANY_ROBOTS:
        for i in range(run.n):
            ax.plot(xy[:, i, 0], xy[:, i, 1], "-", color=colours[i], lw=0.8, alpha=0.7)
    else:
        _paths(ax, xy, colours, 0.8, 0.5)
    labelled = run.n <= MAX_LABELLED_ROBOTS
    entries = [
        ("^", "initial", False),
        ("o", "final" + (" (label: ID N)" if labelled else ""), False),
    ]
    _robots(ax, xy[0], colours, "^", _area(run.n, 46))
    if times.first_stage_two is not None:
        line = run.poses.at(times.first_stage_two)
        ax.scatter(
            line[:, 0],
            line[:, 1],
            marker="s",
            s=_area(run.n, 30),
            facecolors="none",
            edgecolors=colours,
            linewidths=_width(run.n, 1.0),
            zorder=3,
        )
        entries.append(("s", f"the line, t = {times.first_stage_two:.1f} s", True))
    _robots(ax, xy[-1], colours, "o", _area(run.n, 30))
    fit = final_fit(run)
    if fit is not None:
        draw_sites(ax, fit.sites, size=_area(run.n, 110))
        entries.append(("o", f"fitted lattice (error {fit.error:.3f} m)", True))
    _label_ids(ax, xy[-1], _ids(run), colours)
    _set_limits(ax, xy)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    t_end = run.poses.t[-1]
    ax.set_title(f"{_title(run)}; t = 0 to {t_end:.1f} s", fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.5)
    _marker_legend(ax, entries)
    fig.tight_layout()
    return fig


def snapshot_times(run: Run) -> list[tuple[float, str]]:
    """The moments the snapshots show: start, the line, the folding, the end."""
    if not len(run.poses):
        return []
    t0, t1 = float(run.poses.t[0]), float(run.poses.t[-1])
    times = stage_times(run)
    line = times.first_stage_two
    settled = times.formed if times.formed is not None else times.all_stage_two
    out = [(t0, "start")]
    if line is not None:
        out.append((line, "the line, IDs N counted"))
        later = settled if settled is not None and settled > line else t1
        out.append((line + FOLDING_AT * (later - line), "folding into rows"))
    else:
        out += [(t0 + (t1 - t0) / 3, "stage one"), (t0 + 2 * (t1 - t0) / 3, "stage one")]
    out.append((t1, "end"))
    return out


def snapshots(run: Run) -> Figure:
    """Four moments of the run: the start, the counted line, the folding, the rows.

    Robots on the same row (same xi) are joined by a grey line, in the order of their ID
    along the line; the line panel joins all robots in ID order.
    """
    fig, axes = _new(2, 2, height=7.5)
    moments = snapshot_times(run)
    if not moments:
        for ax in axes.flat:
            _no_data(ax, "no pose records")
        return fig
    colours = robot_colours(run.n)
    previous = moments[0][0]
    for ax, (t, what), letter in zip(axes.flat, moments, "abcd", strict=False):
        frame = int(np.argmin(np.abs(run.poses.t - t)))
        xy = run.poses.xy[frame]
        past = (run.poses.t >= previous) & (run.poses.t <= t)
        if run.n <= MANY_ROBOTS:
            for i in range(run.n):
                ax.plot(
                    run.poses.xy[past, i, 0],
                    run.poses.xy[past, i, 1],
                    "-",
                    color=colours[i],
                    lw=0.6,
                    alpha=0.5,
                )
        else:
            _paths(ax, run.poses.xy[past], colours, 0.6, 0.4)
        step = int(np.argmin(np.abs(run.agents.t - t))) if len(run.agents) else None
        ids = _at_step(run, "N", step)
        rows = _at_step(run, "xi", step)
        _join_rows(ax, xy, ids, rows)
        _robots(ax, xy, colours, "^" if letter == "a" else "o", _area(run.n, 30))
        _label_ids(ax, xy, ids.astype(int), colours)
        if letter == "d":
            fit = final_fit(run)
            if fit is not None:
                draw_sites(ax, fit.sites, size=_area(run.n, 100))
            counted = final_rows(run)
            if counted:
                what = "rows " + _rows_text(counted, ", ")
        _set_limits(ax, run.poses.xy[past])
        ax.set_title(f"({letter}) t = {run.poses.t[frame]:.1f} s: {what}", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, lw=0.3, alpha=0.5)
        previous = t
    labels = "labels: ID N; " if run.n <= MAX_LABELLED_ROBOTS else ""
    fig.suptitle(_title(run) + f" — {labels}grey: robots of one row", fontsize=10)
    fig.tight_layout()
    return fig


def _at_step(run: Run, name: str, step: int | None) -> np.ndarray:
    values = run.agents.get(name)
    if values is None or step is None:
        return np.zeros(run.n)
    return np.nan_to_num(values[step], nan=0.0)


def _join_rows(ax: Axes, xy: np.ndarray, ids: np.ndarray, rows: np.ndarray) -> None:
    for r in np.unique(rows):
        members = np.flatnonzero((rows == r) & (ids > 0))
        if len(members) > 1:
            order = members[np.argsort(ids[members])]
            ax.plot(xy[order, 0], xy[order, 1], "-", color="0.55", lw=_width(len(xy), 1.2),
                    zorder=1)  # fmt: skip


# --------------------------------------------------------------------------- error


def error_curve(run: Run) -> pd.DataFrame:
    """The formation error from the poses (K = K̄), at up to ERROR_SAMPLES times.

    Empty when K̄ is unknown, the run has more than MAX_FIT_ROBOTS robots or no pose.
    """
    K = consensus_K(run)
    s1, s2 = run.params.get("s1"), run.params.get("s2")
    if K is None or s1 is None or s2 is None or not len(run.poses) or run.n > MAX_FIT_ROBOTS:
        return pd.DataFrame(columns=["t", "error"])
    frames = np.unique(np.linspace(0, len(run.poses) - 1, ERROR_SAMPLES).astype(int))
    K = min(max(K, 1), run.n)
    errors = [formation_error(run.poses.xy[f], s1, s2, K) for f in frames]
    return pd.DataFrame({"t": run.poses.t[frames], "error": errors})


def error(run: Run) -> Figure:
    """Formation error (Definition 2.1) against time, log scale, stages marked.

    The logged metric (evaluated every run.metric_period with the robots' K) as dots,
    the error of the final K̄ lattice from the poses as a line, the tolerance of
    "formed" dashed; on the right axis, the number of robots in stage two.
    """
    fig, ax = _new(height=4.2)
    times = stage_times(run)
    curve = error_curve(run)
    m = run.metrics.dropna(subset=["t", "error"])
    if m.empty and curve.empty:
        _no_data(ax, "no metric records and no pose records")
        return fig
    floor = 1e-6
    if not curve.empty:
        ax.semilogy(
            curve["t"],
            np.maximum(curve["error"], floor),
            "-",
            color="tab:blue",
            lw=1.2,
            label=f"from poses, K = {consensus_K(run)}",
        )
    if not m.empty:
        ax.semilogy(
            m["t"],
            np.maximum(m["error"], floor),
            "o" if len(m) <= MAX_METRIC_DOTS else "-",  # beyond: dots would merge into a bar
            ms=3,
            lw=1.0,
            color="k",
            label="logged metric",
        )
    s1, s2 = run.params.get("s1"), run.params.get("s2")
    if s1 is not None and s2 is not None:
        ax.axhline(
            FORMED_TOLERANCE * min(s1, s2),
            color="tab:green",
            ls="--",
            lw=0.8,
            label=f"formed tolerance ({FORMED_TOLERANCE:g} min(s1, s2))",
        )
    _mark_stages(ax, times, label=True)
    top = ax.get_ylim()[1]
    for events, marker, colour, label in (
        (run.failsafe, "x", "tab:red", "failsafe (robot stopped)"),
        (run.lost, "v", "tab:purple", "robot lost (liveliness)"),
    ):
        if not events.empty:
            ax.plot(events["t"], np.full(len(events), top), marker, color=colour, label=label)
    stage = run.agents.get("stage")
    if stage is not None and len(stage):
        twin = ax.twinx()
        twin.fill_between(
            run.agents.t,
            (stage == 2).sum(axis=1),
            step="post",
            color="0.85",
            alpha=0.6,
            zorder=0,
            label="robots in stage two",
        )
        twin.set_ylabel("robots in stage two")
        twin.set_ylim(0, run.n * 1.05)
        ax.set_zorder(twin.get_zorder() + 1)
        ax.patch.set_visible(False)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("formation error (m, log scale)")
    ax.set_title(_title(run) + ": distance of the worst robot from its lattice site", fontsize=9)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- consensus


def consensus(run: Run) -> Figure:
    """K, psi and phi of every robot over time, and their disagreement (log scale).

    Consensus is reached where the lines merge and the disagreement (max - min over
    the robots) drops to rounding.
    """
    fig, axes = _new(4, 1, height=8.0, sharex=True)
    names = [("K", "K (robots per row)"), ("psi", "ψ (rad)"), ("phi", "φ (rad)")]
    if not len(run.agents):
        for ax in axes:
            _no_data(ax, "no agents records")
        return fig
    t, colours, times = run.agents.t, robot_colours(run.n), stage_times(run)
    for ax, (name, label) in zip(axes, names, strict=False):
        values = run.agents.get(name)
        if values is None:
            _no_data(ax, f"no {name} in the agents records")
            continue
        _per_robot(ax, t, values, colours, steps=name == "K", legend=name == "K")
        ax.set_ylabel(label)
        _mark_stages(ax, times)
        ax.grid(True, lw=0.3, alpha=0.5)
    spread_ax = axes[3]
    for name, colour in (("psi", "tab:purple"), ("phi", "tab:brown")):
        values = run.agents.get(name)
        if values is not None:
            spread = np.nanmax(values, axis=1) - np.nanmin(values, axis=1)
            spread_ax.semilogy(
                t,
                np.maximum(spread, SPREAD_FLOOR),
                color=colour,
                label=f"{'ψ' if name == 'psi' else 'φ'}: max − min",
            )
    K = run.agents.get("K")
    if K is not None:
        spread_K = np.nanmax(K, axis=1) - np.nanmin(K, axis=1)
        reached = np.flatnonzero(spread_K == 0)
        if len(reached):
            axes[0].set_title(f"K agreed (all equal) from t = {t[reached[0]]:.1f} s", fontsize=8)
    _mark_stages(spread_ax, times, label=True)
    spread_ax.set_ylabel("disagreement (rad)")
    spread_ax.set_xlabel("time t (s)")
    spread_ax.grid(True, which="both", lw=0.3, alpha=0.5)
    spread_ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(_title(run) + ": consensus on K, ψ (heading) and φ (row direction)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.8 if run.n <= MAX_ROBOT_LEGEND else 1, 1))
    _robot_legend(fig, run)
    return fig


def rows_and_ids(run: Run) -> Figure:
    """Row numbers xi and IDs N of every robot over time.

    The xi lines are spread a little apart (ROW_OFFSET) so that robots on the same row
    stay visible; at the right, how many robots end on each row.
    """
    fig, axes = _new(2, 1, height=6.0, sharex=True)
    if not len(run.agents):
        for ax in axes:
            _no_data(ax, "no agents records")
        return fig
    t, colours, times = run.agents.t, robot_colours(run.n), stage_times(run)
    xi, N = run.agents.get("xi"), run.agents.get("N")
    if xi is None:
        _no_data(axes[0], "no xi in the agents records")
    else:
        offsets = (np.arange(run.n) - (run.n - 1) / 2) * (ROW_OFFSET / max(run.n - 1, 1))
        if run.n <= MANY_ROBOTS:
            for i in range(run.n):
                axes[0].plot(
                    t, xi[:, i] + offsets[i], color=colours[i], lw=0.9, drawstyle="steps-post"
                )
        else:
            _per_robot(axes[0], t, xi, colours, steps=True)
        final = xi[-1][np.isfinite(xi[-1])].astype(int)
        top = int(np.nanmax(xi))
        for row in np.unique(final) if top <= MAX_ROW_LABELS else ():
            axes[0].annotate(
                f"{int(np.sum(final == row))} robots",
                (t[-1], row),
                xytext=(4, 0),
                textcoords="offset points",
                va="center",
                fontsize=8,
            )
        if top <= MAX_ROW_LABELS:
            axes[0].set_yticks(range(1, top + 1))
        axes[0].set_ylim(top + 0.6, 0.4)  # row 1 on top, as the rows stack on a page
        axes[0].set_ylabel("row ξ (1 = first row)")
        axes[0].set_title("rows at the end: " + _rows_text(final_rows(run), ", "), fontsize=8)
    if N is None:
        _no_data(axes[1], "no N in the agents records")
    else:
        _per_robot(axes[1], t, N, colours, steps=True, legend=False)
        axes[1].set_ylabel("ID N (0 = not counted)")
        axes[1].set_ylim(-0.5, run.n + 0.5)
    for ax in axes:
        _mark_stages(ax, times, label=ax is axes[1])
        ax.grid(True, lw=0.3, alpha=0.5)
    if axes[1].get_legend_handles_labels()[0]:
        axes[1].legend(loc="center left", fontsize=7)
    axes[1].set_xlabel("time t (s)")
    fig.suptitle(_title(run) + ": counting the line (N) and folding it into rows (ξ)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.8 if run.n <= MAX_ROBOT_LEGEND else 1, 1))
    _robot_legend(fig, run)
    return fig


# --------------------------------------------------------------------------- messages


def messages(run: Run) -> Figure:
    """Delivery decisions over time, the delay histogram and the loss of every link."""
    fig = plt.figure(figsize=(WIDTH_IN, 7.0), dpi=DPI)
    grid = fig.add_gridspec(2, 2, height_ratios=(1.0, 1.1))
    rate_ax = fig.add_subplot(grid[0, :])
    delay_ax, loss_ax = fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1])
    counts = message_counts(run)
    if counts.empty:
        _no_data(rate_ax, "no deliveries records")
    else:
        width = float(counts["width"].max())
        centre = counts["t"] + counts["width"] / 2
        every = run.sampling.decisions_every
        about = "≈ " if every > 1 else ""  # counted on 1 period in `every`, scaled
        for column, colour in (
            ("delivered", "tab:blue"),
            ("dropped", "tab:red"),
            ("rejected", "tab:purple"),
        ):
            rate_ax.plot(
                centre,
                counts[column] / counts["width"],
                color=colour,
                lw=1.0,
                label=f"{column} ({about}{int(counts[column].sum()):,} in all)",
            )
        rate_ax.set_xlabel("time t (s)")
        rate_ax.set_ylabel(f"messages per second\n({width:g} s bins)")
        if every > 1:
            rate_ax.set_title(f"the log kept 1 period in {every}: counts scaled", fontsize=8)
        rate_ax.legend(loc="best", fontsize=7)
        rate_ax.grid(True, lw=0.3, alpha=0.5)
        _mark_stages(rate_ax, stage_times(run))
    delays = run.deliveries["delay"].dropna() if not run.deliveries.empty else pd.Series([])
    if delays.empty:
        _no_data(delay_ax, "no delays logged: every delivery is immediate")
        delay_ax.set_title("message delay", fontsize=9)
    else:
        delay_ax.hist(delays * 1e3, bins=DELAY_BINS, color="tab:blue", alpha=0.8)
        delay_ax.axvline(
            delays.mean() * 1e3,
            color="k",
            ls="--",
            lw=0.8,
            label=f"mean {delays.mean() * 1e3:.1f} ms",
        )
        delay_ax.set_xlabel("delay (ms)")
        delay_ax.set_ylabel("deliveries")
        delay_ax.legend(fontsize=7)
        delay_ax.set_title("message delay", fontsize=9)
    _loss_panel(fig, loss_ax, run)
    fig.suptitle(_title(run) + ": the channel", fontsize=9)
    fig.tight_layout()
    return fig


def _loss_panel(fig: Figure, ax: Axes, run: Run) -> None:
    links = link_loss(run)
    if links.empty:
        _no_data(ax, "no deliveries records")
        ax.set_title("per-link loss", fontsize=9)
        return
    dropped = int(links["dropped"].sum())
    title = f"per-link loss: {dropped:,} of {int(links['decisions'].sum()):,} dropped"
    if run.sampling.decisions_every > 1:
        title += f" (logged: 1 period in {run.sampling.decisions_every})"
    if run.n <= MAX_LOSS_MATRIX:
        matrix = np.full((run.n, run.n), np.nan)
        ok = (links["sender"] < run.n) & (links["receiver"] < run.n) & (links["sender"] >= 0)
        ok &= links["receiver"] >= 0
        good = links[ok]
        matrix[good["receiver"].to_numpy(), good["sender"].to_numpy()] = good["loss"].to_numpy()
        image = ax.imshow(
            matrix,
            vmin=0.0,
            vmax=max(0.05, float(np.nanmax(matrix))),
            cmap="Reds",
            origin="lower",
            interpolation="nearest",
        )
        fig.colorbar(image, ax=ax, label="share of decisions dropped")
        ax.set_xlabel("sender (robot id)")
        ax.set_ylabel("receiver (robot id)")
        ax.set_facecolor("0.92")  # never-in-range pairs
        title += f"\n({len(links):,} links; grey: never in range)"
    else:
        ax.hist(links["loss"], bins=20, color="tab:red", alpha=0.8)
        ax.set_xlabel("share of decisions dropped")
        ax.set_ylabel("links")
    ax.set_title(title, fontsize=9)


# --------------------------------------------------------------------------- timing


def timing(run: Run) -> Figure:
    """Each agent's actual sampling interval over time, and how late its steps started."""
    fig, axes = _new(2, 1, height=6.0)
    frame = run.timing.dropna(subset=["t", "agent"])
    if frame.empty:
        why = f"no timing records: mode {run.mode}"
        if run.T is not None and run.mode in ("sim", "lockstep"):
            why += f", every robot samples every T = {run.T:g} s"
        for ax in axes:
            _no_data(ax, why)
        axes[0].set_title("sampling interval per agent", fontsize=9)
        axes[1].set_title("lateness per agent", fontsize=9)
        fig.tight_layout()
        return fig
    colours = robot_colours(run.n)
    agents = sorted(int(a) for a in frame["agent"].unique())
    if len(agents) > MANY_ROBOTS:
        _timing_of_many(fig, axes, run, frame)
        return fig
    for a in agents:
        rows = frame[frame["agent"] == a].sort_values("t")
        colour = colours[a] if 0 <= a < run.n else "k"
        axes[0].plot(rows["t"], rows["interval"] * 1e3, color=colour, lw=0.7, alpha=0.8)
    if run.T is not None:
        axes[0].axhline(run.T * 1e3, color="k", ls="--", lw=0.8, label=f"T = {run.T * 1e3:g} ms")
        axes[0].legend(loc="upper right", fontsize=7)
    axes[0].set_xlabel("time t (s)")
    axes[0].set_ylabel("sampling interval (ms)")
    axes[0].set_title("actual sampling interval of every agent", fontsize=9)
    axes[0].grid(True, lw=0.3, alpha=0.5)
    data = [frame.loc[frame["agent"] == a, "lateness"].dropna().to_numpy() * 1e3 for a in agents]
    box = axes[1].boxplot(
        data,
        positions=agents,
        widths=0.6,
        patch_artist=True,
        showfliers=False,
        medianprops={"color": "k"},
    )
    for patch, a in zip(box["boxes"], agents, strict=True):
        patch.set_facecolor(colours[a] if 0 <= a < run.n else "0.7")
    axes[1].set_xlabel("agent (robot id)")
    axes[1].set_ylabel("lateness of its steps (ms)")
    axes[1].set_title(
        "how late each agent's steps started (box: quartiles, whiskers: 1.5 IQR)", fontsize=9
    )
    axes[1].grid(True, axis="y", lw=0.3, alpha=0.5)
    fig.suptitle(_title(run) + ": agent clocks", fontsize=9)
    fig.tight_layout()
    return fig


def _timing_of_many(fig: Figure, axes: Any, run: Run, frame: pd.DataFrame) -> None:
    """The timing figure beyond MANY_ROBOTS agents: bands over time, a dot per agent."""
    t = frame["t"].to_numpy(dtype=float)
    edges = np.linspace(float(t.min()), float(t.max()) + 1e-9, TIMING_BINS + 1)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, TIMING_BINS - 1)
    grouped = (frame["interval"] * 1e3).groupby(which)
    centre = (edges[:-1] + edges[1:])[grouped.size().index.to_numpy()] / 2
    low, high = (
        grouped.quantile(BAND_PERCENTILES[0] / 100),
        grouped.quantile(BAND_PERCENTILES[1] / 100),
    )
    axes[0].fill_between(centre, grouped.min(), grouped.max(), color="0.88", lw=0,
                         label="min to max")  # fmt: skip
    axes[0].fill_between(centre, low, high, color="0.7", lw=0,
                         label=f"{BAND_PERCENTILES[0]:g} to {BAND_PERCENTILES[1]:g} %")  # fmt: skip
    axes[0].plot(centre, grouped.median(), color="k", lw=1.0, label="median")
    if run.T is not None:
        axes[0].axhline(run.T * 1e3, color="tab:blue", ls="--", lw=0.8,
                        label=f"T = {run.T * 1e3:g} ms")  # fmt: skip
    axes[0].legend(loc="upper right", fontsize=7)
    axes[0].set_xlabel("time t (s)")
    axes[0].set_ylabel("sampling interval (ms)")
    axes[0].set_title(
        f"sampling interval over the {frame['agent'].nunique():,} agents ({TIMING_BINS} time bins)",
        fontsize=9,
    )
    axes[0].grid(True, lw=0.3, alpha=0.5)
    late = (frame["lateness"] * 1e3).groupby(frame["agent"].astype(int))
    ids = late.median().index.to_numpy()
    colours = robot_colours(run.n)[np.clip(ids, 0, max(run.n - 1, 0))]
    size = _area(len(ids), 16)
    axes[1].scatter(ids, late.quantile(0.95), s=size, color="0.6", label="95th percentile")
    axes[1].scatter(ids, late.median(), s=size, c=colours, label="median")
    axes[1].legend(loc="upper right", fontsize=7)
    axes[1].set_xlabel("agent (robot id)")
    axes[1].set_ylabel("lateness of its steps (ms)")
    axes[1].set_title("how late each agent's steps started", fontsize=9)
    axes[1].grid(True, axis="y", lw=0.3, alpha=0.5)
    fig.suptitle(_title(run) + ": agent clocks", fontsize=9)
    fig.tight_layout()


# --------------------------------------------------------------------------- sweep


def sweep(frame: pd.DataFrame, by: str | None = None) -> Figure:
    """Success rate with 95 % Wilson intervals, and time to form, per swept parameter.

    Args:
        frame: a sweep, from `experiments.analysis.runs.load_sweep`.
        by: the parameter; default `sweep_parameter(frame)`.
    """
    by = by if by is not None else sweep_parameter(frame)
    table = success_table(frame, by)
    fig, (rate_ax, time_ax) = _new(1, 2, height=3.8)
    numeric = table["x"].notna().all() and by is not None
    x = table["x"].to_numpy(dtype=float) if numeric else np.arange(len(table), dtype=float)
    rate = table["rate"].to_numpy(dtype=float)
    err = np.vstack(
        (rate - table["lo"].to_numpy(dtype=float), table["hi"].to_numpy(dtype=float) - rate)
    )
    rate_ax.errorbar(
        x,
        rate,
        yerr=err,
        fmt="o-",
        color="tab:blue",
        capsize=3,
        label="formed / cases (95 % Wilson interval)",
    )
    for xi, (_, row) in zip(x, table.iterrows(), strict=True):
        rate_ax.annotate(
            f"{int(row['formed'])}/{int(row['cases'])}",
            (xi, row["rate"]),
            xytext=(5, 3),
            textcoords="offset points",
            ha="left",
            fontsize=7,
        )
    rate_ax.set_ylim(-0.05, 1.1)
    rate_ax.set_ylabel("success rate")
    rate_ax.set_xlabel(by or "all cases")
    rate_ax.legend(loc="lower left", fontsize=7)
    rate_ax.grid(True, lw=0.3, alpha=0.5)
    formed = frame[frame["formed"] & frame["time_to_form"].notna()]
    if formed.empty:
        _no_data(time_ax, "no case formed")
    else:
        fx = pd.to_numeric(formed[by], errors="coerce") if numeric else np.zeros(len(formed))
        time_ax.plot(
            fx, formed["time_to_form"], "o", ms=3, alpha=0.5, color="tab:blue", label="one case"
        )
        time_ax.plot(x, table["median_time_to_form"], "s-", color="k", ms=4, label="median")
        time_ax.set_xlabel(by or "all cases")
        time_ax.set_ylabel("time to form (s)")
        time_ax.legend(fontsize=7)
        time_ax.grid(True, lw=0.3, alpha=0.5)
    if not numeric:
        for ax in (rate_ax, time_ax):
            ax.set_xticks(x, [str(g) for g in table["group"]], fontsize=7)
    fig.suptitle(f"sweep: {len(frame)} cases, {int(frame['formed'].sum())} formed", fontsize=9)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- animation


def animation_frames(run: Run, max_frames: int = ANIMATION_FRAMES) -> np.ndarray:
    """Indices of the pose samples the animation shows (evenly spaced, the last included)."""
    frames = len(run.poses)
    if frames == 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.linspace(0, frames - 1, min(frames, max_frames)).round().astype(int))


def write_animation(
    run: Run,
    path: str | Path,
    max_frames: int = ANIMATION_FRAMES,
    fps: int = ANIMATION_FPS,
) -> Path:
    """Write an animation of the formation: GIF (Pillow), or MP4 (ffmpeg) for a .mp4 path.

    Robots are dots in their colours with their ID N once counted, a short trail behind
    them; the heading gives the time and how many robots are in stage two.

    The GIF is drawn by blitting: the axes are drawn once and only the robots, trails
    and texts per frame, then the frames go to Pillow (matplotlib's PillowWriter would
    redraw the whole figure twice a frame: 150 frames took 12 s instead of about 2 s).

    Args:
        run: the run (it must have poses).
        path: the file to write; its suffix picks the format.
        max_frames: frames at most; the poses are subsampled evenly.
        fps: frames per second.

    Returns:
        The path written.
    """
    out = Path(path)
    blit = out.suffix != ".mp4"
    scene = _Scene(run, animated=blit)
    frames = animation_frames(run, max_frames)
    try:
        if blit:
            images = _shared_palette(scene.blit(frames))
            images[0].save(
                out,
                save_all=True,
                append_images=images[1:],
                duration=round(1000 / fps),
                loop=0,
            )
        else:
            writer = FFMpegWriter(fps=fps)
            with writer.saving(scene.fig, str(out), ANIMATION_DPI):
                for frame in frames:
                    scene.draw(int(frame))
                    writer.grab_frame()
    finally:
        plt.close(scene.fig)
    return out


def _shared_palette(images: list[Image.Image]) -> list[Image.Image]:
    """The frames in one palette, taken from the first, middle and last frame.

    One palette for all makes the GIF smaller and its encoding about 50 times faster
    than letting Pillow find a palette per frame.
    """
    picks = [images[0], images[len(images) // 2], images[-1]]
    width, height = picks[0].size
    sample = Image.new("RGB", (width * len(picks), height))
    for j, image in enumerate(picks):
        sample.paste(image, (j * width, 0))
    palette = sample.quantize(colors=GIF_COLOURS, method=Image.Quantize.MEDIANCUT)
    return [image.quantize(palette=palette, dither=Image.Dither.NONE) for image in images]


class _Scene:
    """The animation's figure: static axes, and the artists that move from frame to frame."""

    def __init__(self, run: Run, animated: bool) -> None:
        self.run = run
        xy, t, colours = run.poses.xy, run.poses.t, robot_colours(run.n)
        self.fig, ax = plt.subplots(
            figsize=(ANIMATION_SIZE_IN, ANIMATION_SIZE_IN), dpi=ANIMATION_DPI
        )
        _set_limits(ax, xy)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.set_title(_title(run), fontsize=9)
        self.trails = [
            ax.plot([], [], "-", color=colours[i], lw=0.8, alpha=0.6, animated=animated)[0]
            for i in range(run.n if run.n <= MAX_TRAILED_ROBOTS else 0)
        ]
        self.dots = ax.scatter(
            xy[0, :, 0],
            xy[0, :, 1],
            c=colours,
            s=36,
            edgecolors="k",
            linewidths=0.5,
            zorder=4,
            animated=animated,
        )
        self.labels = [
            ax.text(0, 0, "", fontsize=LABEL_FONT, zorder=5, animated=animated)
            for _ in range(run.n if run.n <= MAX_LABELLED_ROBOTS else 0)
        ]
        self.clock = ax.text(
            0.02,
            0.97,
            "",
            transform=ax.transAxes,
            va="top",
            fontsize=9,
            animated=animated,
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.7", "alpha": 0.9},
        )
        self.trail = max(1, int(np.searchsorted(t, t[0] + ANIMATION_TRAIL_S)))
        self.offset = 0.12 * (run.params.get("s1") or 1.0)  # m, ID label beside its robot
        self.fig.tight_layout()

    def draw(self, frame: int) -> None:
        """Move the artists to pose sample `frame`."""
        run = self.run
        xy, now = run.poses.xy, run.poses.t[frame]
        first = max(0, frame - self.trail)
        for i, line in enumerate(self.trails):
            line.set_data(xy[first : frame + 1, i, 0], xy[first : frame + 1, i, 1])
        self.dots.set_offsets(xy[frame])
        step = int(np.argmin(np.abs(run.agents.t - now))) if len(run.agents) else None
        ids = _at_step(run, "N", step).astype(int)
        for i, label in enumerate(self.labels):
            label.set_position((xy[frame, i, 0] + self.offset, xy[frame, i, 1] + self.offset))
            label.set_text(str(ids[i]) if ids[i] > 0 else "")
        in_two = int(np.sum(_at_step(run, "stage", step) == STAGE_TWO))
        self.clock.set_text(f"t = {now:5.1f} s\nstage two: {in_two}/{run.n} robots")

    def blit(self, frames: np.ndarray) -> list[Image.Image]:
        """Each frame as an image: the static figure once, then only the moving artists."""
        canvas = self.fig.canvas
        if not isinstance(canvas, FigureCanvasAgg):  # matplotlib.use("Agg") above
            raise TypeError(f"blit needs the Agg canvas, not {type(canvas).__name__}")
        canvas.draw()
        background = canvas.copy_from_bbox(self.fig.bbox)
        moving = [*self.trails, self.dots, *self.labels, self.clock]
        images = []
        for frame in frames:
            canvas.restore_region(background)
            self.draw(int(frame))
            for artist in moving:
                self.fig.draw_artist(artist)
            rgba = np.asarray(canvas.buffer_rgba())
            images.append(Image.fromarray(rgba[:, :, :3].copy()))
        return images


# --------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class FigureSpec:
    """One figure of a run report.

    Attributes:
        stem: file name without suffix (report_<stem>.png).
        title: a heading.
        caption: what to look for, in a sentence.
        make: draws it.
    """

    stem: str
    title: str
    caption: str
    make: Callable[[Run], Figure]
    any_law: bool | str = False  # drawn for another law's run too (a str: its caption then)


RUN_FIGURES: tuple[FigureSpec, ...] = (
    FigureSpec(
        "trajectories",
        "Trajectories",
        "Like the paper's Fig. 2/3: triangles are the start, dots the end (labelled with "
        "each robot's ID N), hollow squares the line the robots formed before stage two, "
        "grey rings the fitted lattice; the dots should sit in the rings.",
        trajectories,
        "Triangles are the start, dots the end of each robot's path.",
    ),
    FigureSpec(
        "snapshots",
        "Four moments",
        "The random start (a), the line with the IDs N counted 1..n along it (b), the "
        "line folding into rows (c), and the final rows of K̄ robots (d); grey lines join "
        "robots of one row in ID order.",
        snapshots,
    ),
    FigureSpec(
        "error",
        "Formation error",
        "The worst robot's distance from its lattice site (log scale) should fall below "
        "the dashed tolerance after stage two starts and keep falling; the grey area "
        "counts the robots in stage two.",
        error,
        "The law's own formation error (its `measure`, log scale) over the run.",
    ),
    FigureSpec(
        "consensus",
        "Consensus",
        "K, ψ and φ of every robot should merge into one line each; their disagreement "
        "(bottom) should fall to rounding error.",
        consensus,
    ),
    FigureSpec(
        "rows_ids",
        "Rows and IDs",
        "IDs N appear once the line is calm (counted from the leftmost robot), then "
        "robots with N > K̄ leave row 1 and the rows fill up to their final counts.",
        rows_and_ids,
    ),
    FigureSpec(
        "messages",
        "Messages",
        "Delivered, dropped and rejected messages over time, the delay of delivered "
        "messages, and each link's share of dropped messages (sim runs drop nothing).",
        messages,
        True,
    ),
    FigureSpec(
        "timing",
        "Agent timing",
        "Each agent's actual sampling interval against T, and how late its steps "
        "started (async runs; sim and lockstep runs sample every T exactly).",
        timing,
        True,
    ),
)


def run_figures(run: Run) -> list[tuple[FigureSpec, str]]:
    """The figures of `run`'s report, each with its caption: those of its law."""
    if run.rectangle:
        return [(spec, spec.caption) for spec in RUN_FIGURES]
    return [
        (spec, spec.any_law if isinstance(spec.any_law, str) else spec.caption)
        for spec in RUN_FIGURES
        if spec.any_law
    ]


def figure_path(run_dir: Path, spec: FigureSpec) -> Path:
    """Where `zenform report` writes a figure: RUN_DIR/report_<stem>.png."""
    return run_dir / f"report_{spec.stem}.png"


def save(fig: Figure, path: str | Path) -> Path:
    """Save a figure as PNG and close it."""
    out = Path(path)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes (for a notebook's display), closing it."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    plt.close(fig)
    return buffer.getvalue()
