"""What the page shows of a run besides its robots: name, parameters, faults, schedule."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zenform.experiments.run.nemesis import NEMESIS_NAME
from zenform.experiments.run.rundir import CONFIG_NAME, SUMMARY_NAME
from zenform.experiments.run.summary import Summary
from zenform.experiments.run.summary import read_summary as summary_of
from zenform.experiments.view.frames import LATTICE_EVERY_FRAME_MAX_N


@dataclass(frozen=True)
class Outage:
    """One scheduled event of the nemesis, from the config.

    Attributes:
        kind: ``kill``, ``pause`` or ``partition``.
        at: when it strikes, simulated s.
        until: when it ends (restart, resume, heal), or None for a permanent crash.
        robots: the robots it hits.
    """

    kind: str
    at: float
    until: float | None
    robots: tuple[int, ...]

    def as_json(self) -> dict[str, Any]:
        """The event as the page takes it."""
        return {"kind": self.kind, "at": self.at, "until": self.until, "robots": self.robots}


def read_config(run_dir: Path) -> dict[str, Any]:
    """The run's resolved config.toml as a table, or {} if it has none or it is unreadable."""
    try:
        return tomllib.loads((run_dir / CONFIG_NAME).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


def summary_written(run_dir: Path) -> bool:
    """Whether the run's writer is done: it writes summary.json last (atomically)."""
    return (run_dir / SUMMARY_NAME).exists()


def read_summary(run_dir: Path) -> Summary | None:
    """summary.json once the run wrote it, else None (also if it is not a `Summary`)."""
    return summary_of(run_dir / SUMMARY_NAME)


def outages_of(config: dict[str, Any]) -> tuple[Outage, ...]:
    """The nemesis schedule of a config table (ill-formed entries are left out)."""
    events = config.get("faults", {}).get("events", [])
    out = []
    for event in events if isinstance(events, list) else []:
        try:
            at = float(event["at"])
            length = event.get("restart_after", event.get("duration"))
            until = at + float(length) if length is not None else None
            out.append(
                Outage(str(event["kind"]), at, until, tuple(int(r) for r in event["robots"]))
            )
        except (KeyError, TypeError, ValueError):
            continue
    return tuple(out)


def fault_settings(config: dict[str, Any]) -> dict[str, Any]:
    """The fault and clock settings that differ from a perfect network, for the page."""
    shown: dict[str, Any] = {}
    for section in ("faults", "clocks"):
        for key, value in config.get(section, {}).items():
            if key == "events":
                continue
            if value in (0, 0.0, "aligned", "uniform", False) and not isinstance(value, dict):
                continue  # the fault is off
            shown[f"{section}.{key}"] = value
    variant = config.get("agent", {}).get("variant")
    if variant is not None:
        shown["agent.variant"] = variant
    return shown


def nemesis_actions(run_dir: Path) -> list[dict[str, Any]]:
    """What a launcher's nemesis did (`nemesis.jsonl`), as far as it is written."""
    try:
        lines = (run_dir / NEMESIS_NAME).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return []
    actions = []
    for line in lines:
        try:
            record = json.loads(line)
            actions.append({"t": float(record["t"]), "robot": int(record["robot"]),
                            "action": str(record["action"])})  # fmt: skip
        except (ValueError, KeyError, TypeError):
            continue  # a line still being written
    return actions


def run_info(run_dir: Path, head: dict[str, Any] | None, source: str) -> dict[str, Any]:
    """The page's first message: what the run is, from its log's head and its config."""
    config = read_config(run_dir)
    head = head or {}
    params = head.get("params") or config.get("params") or {}
    return {
        "type": "info",
        "source": source,
        "dir": str(run_dir),
        "name": head.get("name") or config.get("name") or run_dir.name,
        "n": head.get("n") or config.get("swarm", {}).get("n"),
        "mode": head.get("mode") or config.get("run", {}).get("mode"),
        "timing": head.get("timing") or config.get("run", {}).get("mode"),
        "seed": head.get("seed", config.get("seed")),
        "params": params,
        "duration": config.get("run", {}).get("duration"),
        "faults": fault_settings(config),
        "schedule": [o.as_json() for o in outages_of(config)],
        "lattice_every_frame_max_n": LATTICE_EVERY_FRAME_MAX_N,
    }
