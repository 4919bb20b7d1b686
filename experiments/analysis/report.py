"""`zenform report RUN_DIR`: the analysis figures as PNGs, an animation, and report.md.

Into a run directory it writes `report_<figure>.png` for every figure of
`experiments.analysis.figures.RUN_FIGURES` (the notebook shows the same ones), `formation.gif`
(or `formation.mp4` with `--animation mp4` where ffmpeg exists), and `report.md`: the
run at a glance, how much of the log was read (a torn log is reported, not refused),
and the pictures with a sentence each on what to look for.

Given a sweep directory instead (no log, but a results table or run directories with
summary.json), it writes `report_sweep.png` and a report.md with the success table.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from zenform.experiments.analysis.runs import (
    LogStats,
    Run,
    is_sweep_dir,
    load_run,
    load_sweep,
    overview,
    success_table,
    sweep_parameter,
)
from zenform.experiments.errors import ExperimentError
from zenform.world.runlog import LOG_NAME

REPORT_NAME = "report.md"
ANIMATION_STEM = "formation"
SWEEP_FIGURE_NAME = "report_sweep.png"
ANIMATION_FORMATS = ("gif", "mp4", "none")


@dataclass(frozen=True)
class ReportFiles:
    """What a report wrote.

    Attributes:
        report: report.md.
        figures: the PNG files.
        animation: the animation, or None.
        log: how much of the log was read (None for a sweep).
    """

    report: Path
    figures: list[Path]
    animation: Path | None
    log: LogStats | None


def write_report(
    path: str | Path,
    animation: str = "gif",
    say: Callable[[str], None] = print,
) -> ReportFiles:
    """Write the figures, the animation and report.md into a run (or sweep) directory.

    Args:
        path: the run directory, or a sweep directory.
        animation: "gif", "mp4" (falls back to GIF without ffmpeg) or "none".
        say: where a line per file written goes.

    Returns:
        The files written.

    Raises:
        ExperimentError: no such directory, no log in it (and not a sweep), or a file
            cannot be written.
    """
    run_dir = Path(path)
    if animation not in ANIMATION_FORMATS:
        raise ExperimentError(f"--animation: expected one of {ANIMATION_FORMATS}, got {animation}")
    if not run_dir.is_dir():
        raise ExperimentError(f"{run_dir}: no such run directory")
    if not (run_dir / LOG_NAME).is_file() and is_sweep_dir(run_dir):
        return _write_sweep_report(run_dir, say)
    run = load_run(run_dir)  # ExperimentError if there is no log
    say(f"log: {run.log.describe()}")
    try:
        return _write_run_report(run, animation, say)
    except OSError as exc:
        raise ExperimentError(f"{run_dir}: cannot write the report: {exc}") from exc


def _write_run_report(run: Run, animation: str, say: Callable[[str], None]) -> ReportFiles:
    # matplotlib loads here, after the arguments are checked
    from zenform.experiments.analysis import figures

    written = []
    sections = []
    for spec, caption in figures.run_figures(run):
        target = figures.figure_path(run.path, spec)
        figures.save(spec.make(run), target)
        written.append(target)
        sections.append(f"## {spec.title}\n\n{caption}\n\n![{spec.title}]({target.name})\n")
        say(f"figure:    {target}")
    movie = None
    if animation != "none" and len(run.poses):
        suffix = animation
        if animation == "mp4" and shutil.which("ffmpeg") is None:
            say("ffmpeg not found: writing a GIF instead of an MP4")
            suffix = "gif"
        movie = figures.write_animation(run, run.path / f"{ANIMATION_STEM}.{suffix}")
        say(f"animation: {movie}")
        ids = ", with their IDs N once counted" if run.rectangle else ""
        sections.append(
            f"## Animation\n\nThe robots over the whole run{ids}"
            f" ({len(figures.animation_frames(run))} frames).\n\n"
            + (
                f"![animation]({movie.name})\n"
                if suffix == "gif"
                else f"[{movie.name}]({movie.name})\n"
            )
        )
    elif animation != "none":
        say("no pose records: no animation")
    report = run.path / REPORT_NAME
    report.write_text(_run_markdown(run, sections), encoding="utf-8")
    say(f"report:    {report}")
    return ReportFiles(report, written, movie, run.log)


def _run_markdown(run: Run, sections: list[str]) -> str:
    lines = [f"# Run report: {run.name} ({run.mode})", ""]
    if run.log.torn:
        lines += [f"**The log is torn** — {run.log.describe()}.", ""]
    else:
        lines += [f"Log: {run.log.describe()}.", ""]
    lines += ["| | |", "|---|---|"]
    lines += [f"| {label} | {_cell(value)} |" for label, value in overview(run) if label != "log"]
    lines.append("")
    return "\n".join(lines) + "\n" + "\n".join(sections)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _write_sweep_report(sweep_dir: Path, say: Callable[[str], None]) -> ReportFiles:
    from zenform.experiments.analysis import figures

    frame = load_sweep(sweep_dir)
    by = sweep_parameter(frame)
    table = success_table(frame, by)
    target = sweep_dir / SWEEP_FIGURE_NAME
    try:
        figures.save(figures.sweep(frame, by), target)
        say(f"figure:    {target}")
        lines = [
            f"# Sweep report: {sweep_dir.name}",
            "",
            f"{len(frame)} cases, {int(frame['formed'].sum())} formed; grouped by "
            f"{by or 'nothing (no parameter varies)'}.",
            "",
            f"| {by or 'group'} | cases | formed | rate | 95 % interval | median time to form |",
            "|---|---|---|---|---|---|",
        ]
        for row in table.itertuples(index=False):
            ttf = row.median_time_to_form
            lines.append(
                f"| {row.group} | {row.cases} | {row.formed} | {row.rate:.1%} | "
                f"{row.lo:.1%} – {row.hi:.1%} | " + ("– |" if math.isnan(ttf) else f"{ttf:.1f} s |")
            )
        lines += [
            "",
            "Success rate with 95 % Wilson intervals, and the time to form of every formed case.",
            "",
            f"![sweep]({target.name})",
            "",
        ]
        report = sweep_dir / REPORT_NAME
        report.write_text("\n".join(lines), encoding="utf-8")
    except OSError as exc:
        raise ExperimentError(f"{sweep_dir}: cannot write the report: {exc}") from exc
    say(f"report:    {report}")
    return ReportFiles(report, [target], None, None)


def report_command(path: Path, animation: str) -> int:
    """`zenform report`: write the report, a line per file; exit status 0."""
    write_report(path, animation)
    return 0
