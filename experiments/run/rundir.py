"""The run directory contract: config.toml, summary.json, the log, trajectories.png."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from zenform.experiments.errors import ExperimentError
from zenform.experiments.run.config import Config, config_to_toml
from zenform.experiments.run.summary import check_summary
from zenform.world.runlog import LOG_NAME

CONFIG_NAME = "config.toml"
SUMMARY_NAME = "summary.json"
TRAJECTORIES_NAME = "trajectories.png"


def prepare(out: str | os.PathLike[str], config: Config) -> Path:
    """Create the run directory, write the resolved config, and start a fresh log."""
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExperimentError(f"--out {path}: cannot make the run directory: {exc}") from exc
    write_atomic(path / CONFIG_NAME, config_to_toml(config))
    (path / LOG_NAME).unlink(missing_ok=True)
    (path / SUMMARY_NAME).unlink(missing_ok=True)
    return path


def write_summary(out: Path, summary: dict[str, Any]) -> Path:
    """Write summary.json atomically (a reader never sees half of it).

    Raises:
        SummaryError: `summary` is not what `experiments.run.summary.Summary` declares.
    """
    check_summary(summary)
    target = out / SUMMARY_NAME
    write_atomic(target, json.dumps(summary, indent=2) + "\n")
    return target


def write_atomic(target: Path, text: str) -> None:
    """Write `text` to a temporary file beside `target`, then rename it over `target`."""
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; the run directory is for everyone to read
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
