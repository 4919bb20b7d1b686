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

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def sim(config_path: Path, out: Path, overrides: Sequence[str], quiet: bool) -> int:
    """Run a config in the synchronous simulator and write the run directory."""
    config = load_config(config_path, overrides)
    # Imported after the config is checked: numpy, scipy and matplotlib take a second to
    # load, and a typo in a config should be reported at once.
    from experiments.simulate import run_sim

    summary = run_sim(config, out, progress=None if quiet else Progress())
    rows = "-".join(str(r) for r in summary["rows"])
    state = "formed" if summary["formed"] else "NOT formed"
    ttf = summary["time_to_form"]
    print(
        f"{config.name}: {state}, rows {rows}, K̄ = {summary['K']}, "
        f"error {summary['formation_error']:.2e} m"
        + (f", formed at t = {ttf:.1f} s" if ttf is not None else "")
        + f", {summary['steps']} steps"
    )
    if not summary["connected"]:
        print(
            f"the r-disk graph lost connectivity at t = {summary['disconnected_at']:.1f} s "
            "(Assumption 2.1 failed; the law does not guarantee it)"
        )
    print(f"plot:    {out / TRAJECTORIES_NAME}")
    print(f"summary: {out / SUMMARY_NAME}")
    print(f"log:     {out / LOG_NAME}")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zenform", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    p_sim = commands.add_parser("sim", help="run a config in the in-process synchronous simulator")
    p_sim.add_argument("config", type=Path, help="the experiment config (TOML)")
    p_sim.add_argument("--out", type=Path, help="run directory (default: runs/<name>)")
    p_sim.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (TOML value)",
    )
    p_sim.add_argument("--quiet", action="store_true", help="no progress line")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `zenform` console script."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "sim":
            out = args.out if args.out is not None else Path("runs") / args.config.stem
            return sim(args.config, out, args.overrides, args.quiet)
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
