"""The `zenform` command line."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from experiments.config import load_config
from experiments.errors import ExperimentError
from experiments.progress import Progress
from experiments.rundir import SUMMARY_NAME, TRAJECTORIES_NAME
from world.runlog import LOG_NAME

EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def sim(config_path: Path, out: Path, overrides: Sequence[str], quiet: bool) -> int:
    """Run a config in the synchronous simulator and write the run directory."""
    config = load_config(config_path, overrides)
    # Imported after the config is checked: numpy, scipy and matplotlib take a second to
    # load, and a typo in a config should be reported at once.
    from experiments.simulate import run_sim

    summary = run_sim(config, out, progress=None if quiet else Progress())
    _report(config.name, summary)
    if not summary["connected"]:
        print(
            f"the r-disk graph lost connectivity at t = {summary['disconnected_at']:.1f} s "
            "(Assumption 2.1 failed; the law does not guarantee it)"
        )
    print(f"plot:    {out / TRAJECTORIES_NAME}")
    print(f"summary: {out / SUMMARY_NAME}")
    print(f"log:     {out / LOG_NAME}")
    return 0


def launch(
    config_path: Path, out: Path, overrides: Sequence[str], quiet: bool, view: bool = False
) -> int:
    """Run a config as processes over Zenoh (lockstep or async) and write the run directory."""
    config = load_config(config_path, overrides)
    from experiments.launch import LaunchError
    from experiments.launch import launch as run_launch

    try:
        summary = run_launch(config, out, quiet=quiet, view=view)
    except LaunchError as exc:
        print(f"zenform: the run failed: {exc}", file=sys.stderr)
        print(f"summary: {out / SUMMARY_NAME}", file=sys.stderr)
        return EXIT_RUN_FAILED
    _report(config.name, summary)
    rejected = summary["messages"]["rejected"]
    if rejected:
        print("rejected: " + ", ".join(f"{k} {v}" for k, v in rejected.items()))
    print(f"plot:    {out / TRAJECTORIES_NAME}")
    print(f"summary: {out / SUMMARY_NAME}")
    print(f"log:     {out / LOG_NAME}")
    return 0


def world(args: argparse.Namespace) -> int:
    """Serve one run as the world (the Zenoh hub) until it ends."""
    config = load_config(args.config, args.overrides)
    from experiments.launch import run_world

    listen = args.listen or ["tcp/127.0.0.1:7447"]
    run = args.run or config.name
    signals = sorted({e.kind for e in config.faults.events if e.kind != "partition"})
    if signals and not args.quiet:
        # the launcher sends kills and pauses; a world on its own has no robot processes
        print(f"zenform world: [[faults.events]] of kind {', '.join(signals)} need "
              "`zenform launch`; this world applies partitions only", file=sys.stderr)  # fmt: skip
    summary = run_world(config, args.out, listen, run, quiet=args.quiet)
    if "error" in summary:
        print(f"zenform world: {summary['error']}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if not args.quiet:
        _report(config.name, summary)
    return 0


def agent(args: argparse.Namespace) -> int:
    """Run robots as agents of a world reached through Zenoh endpoints."""
    from experiments.fleet import parse_ids, run_agents

    if args.timeout <= 0:
        raise ExperimentError(f"--timeout {args.timeout}: expected > 0 seconds")
    return run_agents(
        parse_ids(args.ids),
        args.run,
        args.connect or ["tcp/127.0.0.1:7447"],
        args.log_dir,
        args.parent_pid,
        args.timeout,
    )


def sweep(args: argparse.Namespace) -> int:
    """Run a sweep file (a grid of configs over many seeds) and print its success table."""
    from experiments.sweep import (
        SweepStopped,
        default_workers,
        load_summaries,
        output_paths,
        read_sweep,
        run_sweep,
    )

    if args.scheduler is not None and args.workers is not None:
        raise ExperimentError(
            "--workers: the cluster's workers do the runs of --scheduler; give one of the two"
        )
    spec = read_sweep(args.sweep_file, args.overrides)
    out = args.out or Path("runs") / args.sweep_file.stem
    workers = args.workers if args.workers is not None else default_workers(spec.mode)
    stopped = None
    try:
        run_sweep(spec, out, workers, args.quiet, scheduler=args.scheduler)
    except SweepStopped as exc:  # the outputs hold what was done
        stopped = exc
    paths = output_paths(spec, out)
    print(f"table:   {paths.table_md} ({paths.table_csv.name}; runs: {paths.results_csv.name})")
    for plot in paths.plots:
        print(f"plot:    {plot}")
    print()
    print(paths.table_md.read_text(encoding="utf-8"), end="")
    if stopped is not None:
        print(f"zenform: {stopped}", file=sys.stderr)
        return EXIT_RUN_FAILED
    errors = sum(cell.errors for cell in load_summaries(spec, out))
    if errors:
        print(f"{errors} runs raised an error: see the error column of {paths.results_csv}")
        return EXIT_RUN_FAILED
    return 0


def _report(name: str, summary: dict[str, object]) -> None:
    rows = "-".join(str(r) for r in summary["rows"])  # type: ignore[attr-defined]
    state = "formed" if summary["formed"] else "NOT formed"
    ttf = summary["time_to_form"]
    print(
        f"{name}{'' if summary['mode'] == 'sim' else ' (' + summary['mode'] + ')'}: "
        f"{state}, rows {rows}, K̄ = {summary['K']}, "
        f"error {summary['formation_error']:.2e} m"
        + (f", formed at t = {ttf:.1f} s" if ttf is not None else "")
        + f", {summary['steps']} steps"
    )


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, help="the experiment config (TOML)")
    p.add_argument("--out", type=Path, help="run directory (default: runs/<config name>)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (TOML value)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zenform", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    p_sim = commands.add_parser("sim", help="run a config in the in-process synchronous simulator")
    _add_config_args(p_sim)
    p_launch = commands.add_parser(
        "launch", help="run a config as a world process and one process per robot over Zenoh"
    )
    _add_config_args(p_launch)
    p_launch.add_argument(
        "--view", action="store_true", help="serve the run's live page too (address printed)"
    )
    p_world = commands.add_parser("world", help="serve a run as the world (the Zenoh hub)")
    _add_config_args(p_world)
    p_world.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)",
    )
    p_world.add_argument("--run", help="the run's name in its keys (default: the config's name)")
    p_agent = commands.add_parser("agent", help="run robots that join a world over Zenoh")
    p_agent.add_argument(
        "--id",
        dest="ids",
        action="append",
        required=True,
        metavar="IDS",
        help="robot ids: 3, 0-6 or 1,4,5 (repeatable); one process per robot",
    )
    p_agent.add_argument("--run", required=True, help="the run's name (as given to the world)")
    p_agent.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="the world's endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    p_agent.add_argument("--log-dir", type=Path, help="where each robot writes its own log")
    p_agent.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p_agent.add_argument(
        "--timeout", type=float, default=60.0, help="seconds to wait for the world (default 60)"
    )
    p_sweep = commands.add_parser(
        "sweep", help="run a sweep file: a grid of configs over many seeds, tabulated"
    )
    p_sweep.add_argument("sweep_file", type=Path, help="the sweep (TOML)")
    p_sweep.add_argument("--out", type=Path, help="sweep directory (default: runs/<file stem>)")
    p_sweep.add_argument(
        "--workers", type=int, help="worker processes (default: cores in sim mode, 1 in launch)"
    )
    p_sweep.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run on the Dask cluster of this scheduler (sim mode; see README)",
    )
    p_sweep.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key of every run (TOML value)",
    )
    p_sweep.add_argument("--quiet", action="store_true", help="no progress line")
    p_report = commands.add_parser(
        "report", help="write a run's figures, an animation and report.md into its directory"
    )
    p_report.add_argument("run_dir", type=Path, help="the run directory (or a sweep directory)")
    p_report.add_argument(
        "--animation", choices=("gif", "mp4", "none"), default="gif", help="default gif"
    )
    p_view = commands.add_parser(
        "view", help="watch a run in the browser: replay its log, or follow it live (--live)"
    )
    p_view.add_argument("run_dir", type=Path, help="the run directory")
    p_view.add_argument(
        "--live", action="store_true", help="watch the launched run over Zenoh as it goes"
    )
    p_view.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: free)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `zenform` console script."""
    args = _parser().parse_args(argv)
    try:
        if args.command in ("sim", "launch", "world") and args.out is None:
            args.out = Path("runs") / args.config.stem
        if args.command == "sim":
            return sim(args.config, args.out, args.overrides, args.quiet)
        if args.command == "launch":
            return launch(args.config, args.out, args.overrides, args.quiet, args.view)
        if args.command == "world":
            return world(args)
        if args.command == "agent":
            return agent(args)
        if args.command == "sweep":
            return sweep(args)
        if args.command == "report":
            from experiments.report import report_command  # matplotlib: loaded only here

            return report_command(args.run_dir, args.animation)
        if args.command == "view":
            from experiments.view.server import view_command  # aiohttp: loaded only here

            return view_command(args.run_dir, args.live, args.port)
    except ExperimentError as exc:
        print(f"zenform: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("zenform: interrupted; the run directory holds what was done", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # output piped into e.g. `head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
