"""The `zenform` command line."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from zenform.experiments.errors import ExperimentError
from zenform.experiments.progress import Progress
from zenform.experiments.run.config import load_config
from zenform.experiments.run.rundir import SUMMARY_NAME, TRAJECTORIES_NAME
from zenform.world.runlog import LOG_NAME

EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def sim(config_path: Path, out: Path, overrides: Sequence[str], quiet: bool) -> int:
    """Run a config in the synchronous simulator and write the run directory."""
    config = load_config(config_path, overrides)
    # Imported after the config is checked: numpy, scipy and matplotlib take a second to
    # load, and a typo in a config should be reported at once.
    from zenform.experiments.run.simulate import run_sim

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


def launch(args: argparse.Namespace) -> int:
    """Run a config as processes over Zenoh (lockstep or async) and write the run directory."""
    config, out, quiet = load_config(args.config, args.overrides), args.out, args.quiet
    if args.tls is not None:
        from zenform.experiments.run.certs import check_launch_certificates

        check_launch_certificates(args.tls, config.swarm.n)
    from zenform.experiments.run.launch import LaunchError
    from zenform.experiments.run.launch import launch as run_launch

    try:
        summary = run_launch(
            config, out, quiet=quiet, insecure=args.insecure, view=args.view, tls=args.tls
        )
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


def _access(args: argparse.Namespace, endpoints: Sequence[str]) -> Access:
    """The --credentials / --tls / --insecure of `zenform world` and `zenform agent`."""
    from zenform.experiments.run.fleet import INSECURE_WARNING, Access, check_insecure
    from zenform.transport.errors import TransportError
    from zenform.transport.keys import Keys
    from zenform.transport.session import check_endpoint

    try:  # bad input first, in one line, before any warning
        if args.run is not None:
            Keys(args.run)
        for endpoint in endpoints:
            check_endpoint(endpoint)
    except TransportError as exc:
        raise ExperimentError(str(exc)) from None
    if args.parent_pid is not None:  # a child of a launcher that already said it all
        return Access(args.credentials, args.tls)
    if args.insecure and args.credentials is not None:
        raise ExperimentError("--insecure and --credentials: choose one")
    if not args.insecure and args.credentials is None:
        raise ExperimentError(
            "--credentials FILE: expected a credentials file (zenform world makes it if "
            "missing), or --insecure to run without authentication"
        )
    access = Access(args.credentials, args.tls)
    check_insecure(access, endpoints, args.allow_insecure_network)
    if access.insecure:
        print(INSECURE_WARNING.format(where=", ".join(endpoints)), file=sys.stderr)
    return access


if TYPE_CHECKING:
    from zenform.experiments.run.fleet import Access


def world(args: argparse.Namespace) -> int:
    """Serve one run as the world (the Zenoh hub) until it ends."""
    config = load_config(args.config, args.overrides)
    from zenform.experiments.run.launch import run_world

    listen = args.listen or ["tcp/127.0.0.1:7447"]
    run = args.run or config.name
    access = _access(args, listen)
    if args.credentials is not None and not args.credentials.exists():
        from zenform.transport.security import Credentials, write_credentials

        write_credentials(args.credentials, Credentials.fresh(config.swarm.n))
        print(f"zenform world: made {args.credentials} (0600): give each robot host a copy",
              file=sys.stderr)  # fmt: skip
    signals = sorted({e.kind for e in config.faults.events if e.kind != "partition"})
    if signals and not args.quiet:
        # the launcher sends kills and pauses; a world on its own has no robot processes
        print(f"zenform world: [[faults.events]] of kind {', '.join(signals)} need "
              "`zenform launch`; this world applies partitions only", file=sys.stderr)  # fmt: skip
    summary = run_world(
        config, args.out, listen, run, args.quiet, access, args.parent_pid, not args.no_rate_limit
    )
    if "error" in summary:
        print(f"zenform world: {summary['error']}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if not args.quiet:
        _report(config.name, summary)
    return 0


def agent(args: argparse.Namespace) -> int:
    """Run robots as agents of a world reached through Zenoh endpoints."""
    from zenform.experiments.run.fleet import parse_ids, run_agents

    if args.timeout <= 0:
        raise ExperimentError(f"--timeout {args.timeout}: expected > 0 seconds")
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    ids = parse_ids(args.ids)
    if args.per_process < 1:
        raise ExperimentError(f"--per-process {args.per_process}: expected an int >= 1")
    access = _access(args, connect)
    return run_agents(
        ids, args.run, connect, args.log_dir, args.parent_pid, args.timeout, access,
        args.per_process,
    )  # fmt: skip


def certs(args: argparse.Namespace) -> int:
    """Make a certificate authority, the world's certificate and one per robot."""
    from zenform.experiments.run.certs import make_certificates

    made = make_certificates(args.dir, args.n, args.host or ["localhost", "127.0.0.1"])
    print(f"{len(made)} files in {args.dir}: give each host ca.pem and its own pair "
          "(world.pem, robot-<id>.pem, observer.pem and their -key.pem); keep ca-key.pem "
          "off the network")  # fmt: skip
    return 0


def sweep(args: argparse.Namespace) -> int:
    """Run a sweep file (a grid of configs over many seeds) and print its success table."""
    from zenform.experiments.sweep.grid import SweepStopped, default_workers, read_sweep, run_sweep
    from zenform.experiments.sweep.outputs import load_summaries, output_paths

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


def _report(name: str, summary: dict[str, Any]) -> None:
    state = "formed" if summary["formed"] else "NOT formed"
    ttf = summary["time_to_form"]
    if "rows" in summary:  # the rectangle law's
        shape = f"rows {'-'.join(str(r) for r in summary['rows'])}, K̄ = {summary['K']}, "
    else:
        shape = f"law {summary['law']}, "
    print(
        f"{name}{'' if summary['mode'] == 'sim' else ' (' + summary['mode'] + ')'}: "
        f"{state}, {shape}"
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


def _add_access_args(p: argparse.ArgumentParser, credentials_help: str) -> None:
    p.add_argument(
        "--credentials", type=Path, metavar="FILE",
        help=f"the run's credentials (JSON, mode 0600; {credentials_help})",
    )  # fmt: skip
    p.add_argument(
        "--tls", type=Path, metavar="DIR",
        help="certificates from `zenform certs DIR`, for tls/ endpoints (mutual TLS)",
    )  # fmt: skip
    p.add_argument("--insecure", action="store_true", help="no authentication (loopback only)")
    p.add_argument(
        "--allow-insecure-network", action="store_true",
        help="allow --insecure on an endpoint other hosts can reach",
    )  # fmt: skip
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)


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
    p_launch.add_argument(
        "--insecure", action="store_true",
        help="no authentication nor access control (loopback only; said on the terminal)",
    )  # fmt: skip
    p_launch.add_argument(
        "--tls", type=Path, metavar="DIR",
        help="mutual TLS on the run's loopback endpoint, with the certificates of "
        "`zenform certs DIR --n N` (its default hosts: the world's must name 127.0.0.1)",
    )  # fmt: skip
    p_world = commands.add_parser("world", help="serve a run as the world (the Zenoh hub)")
    _add_config_args(p_world)
    p_world.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)",
    )
    p_world.add_argument("--run", help="the run's name in its keys (default: the config's name)")
    _add_access_args(p_world, "made with fresh passwords if missing")
    p_world.add_argument("--no-rate-limit", action="store_true", help=argparse.SUPPRESS)
    p_agent = commands.add_parser("agent", help="run robots that join a world over Zenoh")
    p_agent.add_argument(
        "--id",
        dest="ids",
        action="append",
        required=True,
        metavar="IDS",
        help="robot ids: 3, 0-6 or 1,4,5 (repeatable)",
    )
    p_agent.add_argument(
        "--per-process", type=int, default=1, metavar="K",
        help="robots hosted by each process, each its own agent and session "
        "(default 1: one process per robot)",
    )  # fmt: skip
    p_agent.add_argument("--run", required=True, help="the run's name (as given to the world)")
    p_agent.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="the world's endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    p_agent.add_argument("--log-dir", type=Path, help="where each robot writes its own log")
    _add_access_args(p_agent, "the file of the world's host, or its robots' part")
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
    p_certs = commands.add_parser(
        "certs", help="make a CA and certificates for the world, each robot and the observer"
    )
    p_certs.add_argument("dir", type=Path, help="where to write them (made if missing)")
    p_certs.add_argument("--n", type=int, required=True, help="number of robots")
    p_certs.add_argument(
        "--host", action="append",
        help="a DNS name or IP address of the world's host (repeatable; default localhost, "
        "127.0.0.1): robots check the world's certificate against it",
    )  # fmt: skip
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
            return launch(args)
        if args.command == "world":
            return world(args)
        if args.command == "agent":
            return agent(args)
        if args.command == "sweep":
            return sweep(args)
        if args.command == "certs":
            return certs(args)
        if args.command == "report":
            from zenform.experiments.analysis.report import (
                report_command,  # matplotlib: loaded only here
            )

            return report_command(args.run_dir, args.animation)
        if args.command == "view":
            from zenform.experiments.view.server import view_command  # aiohttp: loaded only here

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
