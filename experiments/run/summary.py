"""summary.json, typed once: what a finished run says of itself.

`Summary` declares every key a run's summary.json may hold: the keys of every run
(`experiments.run.simulate.run_summary`), the rectangle law's (Definition 2.1's fit, K̄,
the rows, the stages' moments), a law of the user's own (`law_params`) and a launch's
(its processes, timing, security, failure). The writers build the plain dict and
`rundir.write_summary` checks it against `Summary` before it writes (a key that is not
declared here, or a value of another type, is a bug, and raises); `read_summary` reads a
file back into a `Summary`, which analysis, the view and the sweeps use.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgspec
from msgspec import Struct

__all__ = [
    "ExitCodes",
    "Host",
    "Lateness",
    "Messages",
    "Params",
    "Processes",
    "Security",
    "Summary",
    "SummaryError",
    "check_summary",
    "read_summary",
]


class SummaryError(ValueError):
    """A summary that is not what `Summary` declares."""


class Messages(Struct, frozen=True, forbid_unknown_fields=True):
    """The run's messages: sent, delivered, dropped, and rejected by reason."""

    sent: int
    delivered: int
    dropped: int
    rejected: dict[str, int]
    rejected_total: int


class Params(Struct, frozen=True, forbid_unknown_fields=True):
    """The config's [params]: s1, s2, r (m), T (s), v0, vmax (m/s)."""

    s1: float
    s2: float
    r: float
    T: float
    v0: float
    vmax: float


class Host(Struct, frozen=True, forbid_unknown_fields=True):
    """One agent process of a launch: its pid and the robots it held."""

    pid: int
    robots: list[int]


class Processes(Struct, frozen=True, forbid_unknown_fields=True):
    """A launch's processes: the world's pid, each robot's (by id), each host's robots."""

    world: int | None
    agents: list[int]
    hosts: list[Host]


class ExitCodes(Struct, frozen=True, forbid_unknown_fields=True):
    """A launch's exit codes: the world's, and each robot's process's (by id)."""

    world: int | None
    agents: list[int | None]


class Lateness(Struct, frozen=True, forbid_unknown_fields=True):
    """An async launch's sampling lateness, in periods T: median, 99th percentile, samples."""

    p50: float | None
    p99: float | None
    steps: int


class Security(Struct, frozen=True, forbid_unknown_fields=True):
    """What protected a launch, and what its hub refused."""

    auth: str
    access_control: bool
    tls: bool
    insecure: bool
    refused: dict[str, Any] | None


class Summary(Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """A run's summary.json (docs/DESIGN's run directory contract).

    Attributes:
        name: the config's name.
        n: robots.
        mode: "sim", or the launch's timing ("lockstep", "async").
        seed: the run's seed.
        formed: whether the formation was formed at the end (or when the run stopped).
        formation_error: the formation error at the end, m (the law's metric).
        time_to_form: when it first formed, s (None if never).
        steps: steps (lockstep) or periods (async) run.
        final_time: simulated s at the end.
        stop_reason: "formed", "duration", "error", ...
        final_positions: every robot's [x, y] at the end, m.
        messages: the run's message counts.
        params: the config's [params].
        timing: the run's timing: "lockstep" or "async".
        law: "rectangle", "triangle", "diamond" or "package.module:Name".
        variant: "paper" or "robust".
        engine: "fast" or "reference".
        formation_velocity: the swarm's mean velocity at the end, m/s.
        formation_speed: its norm, m/s.
        connected: whether the r-disk graph stayed connected.
        disconnected_at: when it first was not, s.
        K: the rectangle law's consensus K̄ (None if not agreed).
        formed_strict: Definition 2.1 read literally ((2) as printed, φ̄ in [0, π)).
        formed_tolerance: the error below which it counts as formed, m.
        rows: the fitted lattice's row lengths.
        robot_rows: each robot's own ξ at the end.
        ids: each robot's own N at the end.
        stage_two_at: when the first robot entered stage two, s.
        agreed_at: when K̄ was agreed, s.
        aligned_at: when the line was aligned, s.
        counted_at: when the count was done, s.
        phases: the time in each phase, s (docs/scaling.md).
        psi: each robot's ψ at the end, rad.
        law_params: a law of the user's own: its [law] table.
        wall_seconds: a launch: wall s the world ran.
        security: a launch: what protected it.
        error: what went wrong, if the run failed.
        processes: a launch's processes.
        exit_codes: their exit codes.
        lateness: an async launch's sampling lateness.
        too_late: the fraction of its deliveries that came after their sample.
        deliveries_timed: the deliveries timed.
        nemesis: a launch's nemesis actions as carried out.
        log_bytes_read: a run whose world died: the log bytes its summary was made from.
    """

    name: str
    n: int
    mode: str
    seed: int
    formed: bool
    formation_error: float | None
    time_to_form: float | None
    steps: int
    final_time: float
    stop_reason: str
    final_positions: list[tuple[float, float]]
    messages: Messages
    params: Params
    timing: str | None = None
    law: str | None = None
    variant: str | None = None
    engine: str | None = None
    formation_velocity: tuple[float, float] | None = None
    formation_speed: float | None = None
    connected: bool | None = None
    disconnected_at: float | None = None
    K: int | None = None
    formed_strict: bool | None = None
    formed_tolerance: float | None = None
    rows: list[int] = []
    robot_rows: list[int] | None = None
    ids: list[int] | None = None
    stage_two_at: float | None = None
    agreed_at: float | None = None
    aligned_at: float | None = None
    counted_at: float | None = None
    phases: dict[str, float | None] | None = None
    psi: list[float] | None = None
    law_params: dict[str, Any] | None = None
    wall_seconds: float | None = None
    security: Security | None = None
    error: str | None = None
    processes: Processes | None = None
    exit_codes: ExitCodes | None = None
    lateness: Lateness | None = None
    too_late: float | None = None
    deliveries_timed: int | None = None
    nemesis: list[dict[str, Any]] | None = None
    log_bytes_read: int | None = None


def check_summary(summary: Mapping[str, Any]) -> Summary:
    """`summary` as a `Summary`.

    Raises:
        SummaryError: a key `Summary` does not declare, one it requires missing, or a
            value of another type (the message names it).
    """
    try:
        return msgspec.convert(dict(summary), Summary, strict=True)
    except msgspec.ValidationError as exc:
        raise SummaryError(f"summary.json: {exc}") from None


def read_summary(path: Path) -> Summary | None:
    """A run's summary.json, or None.

    None if there is none (a run still going, or killed), it is not JSON, or it is not a
    `Summary` (a zenform of another version wrote it).
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))  # NaN and inf as written
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    try:
        return check_summary(data)
    except SummaryError:
        return None
