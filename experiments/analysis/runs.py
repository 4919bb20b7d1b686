"""Reading run and sweep directories into numpy arrays and pandas frames.

`load_run(path)` reads any run directory (`zenform sim`, and `zenform launch` in lockstep
or async mode) into a `Run`: ground-truth poses over time, every robot's coordination
variables per step, every delivery decision, agent timing, rejected messages and
failsafe events. It is built for logs as they are found, not as they should be:

- a torn or corrupt tail (a killed run) is skipped and counted (`Run.log`);
- a record kind that is absent gives an empty frame with the usual columns;
- a field that is absent gives NaN (or an empty column), never an error;
- a malformed record (a list of the wrong length, a non-numeric value) is skipped and
  counted in `LogStats.skipped`;
- `summary.json` may be missing (a run still going, or killed), or of another version
  (not an `experiments.run.summary.Summary`): `Run.summary` is then None.

`load_sweep(path)` reads a sweep directory into one frame, a row per case: from a
`results.jsonl` (one JSON object per case) or `results.csv` table if there is one, else
from the `summary.json` (and `config.toml`) of every run directory below it.

Units: times in simulated seconds, positions in metres, angles in radians.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pandas as pd

from zenform.agents.state import STAGE_RECTANGLE
from zenform.experiments.errors import ExperimentError
from zenform.experiments.run.laws import LATTICES, RECTANGLE
from zenform.experiments.run.rundir import CONFIG_NAME, SUMMARY_NAME
from zenform.experiments.run.summary import Summary, read_summary
from zenform.experiments.sweep.stats import wilson_interval
from zenform.world.formation import LatticeFit, fit_lattice
from zenform.world.runlog import (
    DELIVERED,
    DUPLICATE,
    FULL_LOG,
    LOG_NAME,
    LogPolicy,
    gc_paused,
    read_log,
)

RESULTS_JSONL = "results.jsonl"
RESULTS_CSV = "results.csv"
DEFAULT_RUN = Path("runs") / "paper-fig2"  # the demo's run (`make demo`), from the repo root
ENV_RUN = "ZENFORM_RUN"
ENV_SWEEP = "ZENFORM_SWEEP"

MESSAGE_BINS = 200  # time bins of the message counts over a run
BIN_EDGE_NUDGE = 1e-6  # fraction of a bin: rounding slack of times on bin edges
MAX_SWEEP_GROUPS = 8  # a numeric sweep parameter with more distinct values is binned
SWEEP_BINS = 6

AGENT_FIELDS = ("K", "psi", "phi", "xi", "N", "stage", "anchor", "descending", "calm")
DELIVERY_COLUMNS = ("t", "k", "sender", "receiver", "outcome", "seq", "delay", "delivered")
METRIC_COLUMNS = ("t", "error", "K", "formed")
TIMING_COLUMNS = ("t", "agent", "k", "interval", "lateness")
REJECTED_COLUMNS = ("t", "reason", "count")
FAILSAFE_COLUMNS = ("t", "agent", "reason")
LOST_COLUMNS = ("t", "agent")
_RECORD_META = frozenset({"kind", "k", "t"})

# Parameters a sweep most likely varies, most interesting first (config keys as flattened
# by `load_sweep`, then the bare names a results table may use).
SWEEP_PARAMETERS = (
    "faults.loss",
    "faults.delay",
    "faults.jitter",
    "faults.duplicate",
    "faults.reorder",
    "clocks.skew",
    "clocks.jitter",
    "loss",
    "delay",
    "jitter",
    "skew",
    "n",
    "K",
    "s1",
    "s2",
    "r",
)
# Outcome columns of a sweep table: never taken as the parameter swept.
SWEEP_OUTCOMES = frozenset(
    {
        "formed",
        "time_to_form",
        "formation_error",
        "error",
        "steps",
        "final_time",
        "seed",
        "wall",
        "index",
        "connected",
        "disconnected_at",
        "stage_two_at",
        "formation_speed",
        "formed_tolerance",
    }
)


# --------------------------------------------------------------------------- containers


@dataclass(frozen=True)
class LogStats:
    """How much of a log was read.

    Attributes:
        bytes_read: bytes the complete records span.
        bytes_total: size of the file.
        records: complete records read.
        skipped: complete records that were malformed and left out.
    """

    bytes_read: int
    bytes_total: int
    records: int
    skipped: int = 0

    @property
    def torn(self) -> bool:
        """Whether the file did not end on a record boundary (a tail was skipped)."""
        return self.bytes_read < self.bytes_total

    @property
    def fraction(self) -> float:
        """Share of the file's bytes read (1.0 for an empty file)."""
        return self.bytes_read / self.bytes_total if self.bytes_total else 1.0

    def describe(self) -> str:
        """One sentence: how much was read, and whether a torn tail was skipped."""
        text = (
            f"read {self.bytes_read:,} of {self.bytes_total:,} bytes of the log "
            f"({100.0 * self.fraction:.1f} %), {self.records:,} records"
        )
        if self.torn:
            text += (
                f"; the log is torn: the last {self.bytes_total - self.bytes_read:,} bytes "
                "(an incomplete record) were skipped"
            )
        else:
            text += "; the log is complete"
        if self.skipped:
            text += f"; {self.skipped:,} malformed records were left out"
        return text


@dataclass(frozen=True)
class Poses:
    """Ground-truth poses over time.

    Attributes:
        t: (F,) simulated time of each sample, s.
        k: (F,) step (or world sample) index of each sample.
        xy: (F, n, 2) positions, m; index = robot id.
    """

    t: np.ndarray
    k: np.ndarray
    xy: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def at(self, time: float) -> np.ndarray:
        """(n, 2) the sample nearest to `time` (the poses must not be empty)."""
        return self.xy[int(np.argmin(np.abs(self.t - time)))]


@dataclass(frozen=True)
class AgentSeries:
    """Every robot's coordination variables over time.

    Attributes:
        t: (S,) simulated time of each record, s.
        k: (S,) step number (in async runs: the world's sample index).
        values: variable name -> (S, n) float array (NaN where a record lacked it);
            booleans are 0/1. The names are the log's: K, psi, phi, xi, N, stage,
            anchor, descending, calm, and whatever else the writer added.
    """

    t: np.ndarray
    k: np.ndarray
    values: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def get(self, name: str) -> np.ndarray | None:
        """(S, n) values of one variable, or None when the log has none of it."""
        return self.values.get(name)

    def final(self, name: str) -> np.ndarray | None:
        """(n,) the last record's values of one variable, or None."""
        v = self.values.get(name)
        return v[-1] if v is not None and len(v) else None


@dataclass(frozen=True)
class StageTimes:
    """When the run passed its milestones (s, or None if it did not).

    Attributes:
        first_stage_two: the first robot entered stage two (the line was counted).
        all_stage_two: every robot was in stage two.
        formed: the formation first met Definition 2.1 (`time_to_form`).
    """

    first_stage_two: float | None
    all_stage_two: float | None
    formed: float | None


@dataclass(frozen=True)
class Run:
    """A run directory as read back.

    Attributes:
        path: the run directory.
        info: the log's `run` record ({} if it was lost).
        summary: summary.json (None if absent or unreadable).
        end: the log's `end` record, or None (a killed run).
        log: how much of the log was read.
        n: robots.
        mode: "sim", "lockstep", "async" (or "unknown").
        name: the run's name.
        params: s1, s2, r, T, v0, vmax as far as known.
        poses: ground-truth poses.
        agents: coordination variables.
        deliveries: one row per delivery decision: t, k, sender, receiver, outcome
            (0 = delivered, 1 lost; the extra copies of duplicated messages, outcome 2,
            are left out), seq (the
            sender's sequence number, NaN if not logged), delay (s, NaN if not logged
            or not delivered), delivered (bool).
        metrics: t, error (m), K (consensus or NaN), formed.
        timing: t, agent, k, interval (s), lateness (s): agents' sampling (async runs).
        rejected: t, reason, count: cumulative count of rejected messages per reason.
        failsafe: t, agent, reason: a robot stopped moving (it lost its pose).
        lost: t, agent: a robot's liveliness token vanished (launch runs).
        sampling: which periods' records the log kept (the run record's `log`; a log
            without one kept every record): poses and variables every
            `state_every`-th step, deliveries and timing every `decisions_every`-th.
    """

    path: Path
    info: dict[str, Any]
    summary: Summary | None
    end: dict[str, Any] | None
    log: LogStats
    n: int
    mode: str
    name: str
    params: dict[str, float]
    poses: Poses
    agents: AgentSeries
    deliveries: pd.DataFrame
    metrics: pd.DataFrame
    timing: pd.DataFrame
    rejected: pd.DataFrame
    failsafe: pd.DataFrame
    lost: pd.DataFrame
    sampling: LogPolicy = FULL_LOG

    @property
    def T(self) -> float | None:
        """The sampling period, s, if known."""
        return self.params.get("T")

    @property
    def law(self) -> str:
        """The law it ran: "rectangle" (the paper's), or a law's "package.module:Name"."""
        return str(self.info.get("law") or (self.summary and self.summary.law) or RECTANGLE)

    @property
    def rectangle(self) -> bool:
        """Whether it ran the paper's law or a pattern of it (whose variables the figures draw)."""
        return self.law in LATTICES


# --------------------------------------------------------------------------- run loader


def default_run_dir() -> Path:
    """The run directory the notebook reads: $ZENFORM_RUN, else the demo's runs/paper-fig2.

    A relative $ZENFORM_RUN is taken from the current directory; the default is taken
    from the repository root (the parent of the `experiments` package), so that the
    notebook finds it whether Jupyter starts in the root or in experiments/.
    """
    value = os.environ.get(ENV_RUN)
    if value:
        return Path(value)
    return Path(__file__).resolve().parents[2] / DEFAULT_RUN


def load_run(path: str | os.PathLike[str]) -> Run:
    """Read a run directory.

    Args:
        path: the run directory (or its log file).

    Returns:
        The run, with every frame present (empty where the log has no such records).

    Raises:
        ExperimentError: the directory does not exist, or holds no log.
    """
    run_dir = Path(path)
    if run_dir.is_file() and run_dir.name == LOG_NAME:
        run_dir = run_dir.parent
    if not run_dir.is_dir():
        raise ExperimentError(f"{run_dir}: no such run directory")
    log_path = run_dir / LOG_NAME
    if not log_path.is_file():
        raise ExperimentError(f"{run_dir}: no {LOG_NAME} in it (not a run directory?)")
    with gc_paused():  # tens of millions of objects in a large log, no cycles
        return _load(run_dir, log_path)


def _load(run_dir: Path, log_path: Path) -> Run:
    try:
        contents = read_log(log_path)
    except OSError as exc:
        raise ExperimentError(f"{log_path}: cannot read the log: {exc}") from exc
    summary = read_summary(run_dir / SUMMARY_NAME)
    records = contents.records
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        by_kind.setdefault(str(record.get("kind")), []).append(record)
    info = by_kind.get("run", [{}])[0]
    n = _robot_count(info, summary, by_kind.get("pose", []), by_kind.get("agents", []))
    poses, bad_poses = _poses(by_kind.get("pose", []), n)
    agents, bad_agents = _agents(by_kind.get("agents", []), n)
    deliveries, bad_deliveries = _deliveries(by_kind.get("deliveries", []))
    params = _params(info, summary)
    ends = by_kind.get("end", [])
    stats = LogStats(
        contents.bytes_read,
        contents.bytes_total,
        len(records),
        bad_poses + bad_agents + bad_deliveries,
    )
    return Run(
        path=run_dir,
        info=info,
        summary=summary,
        end=ends[-1] if ends else None,
        log=stats,
        n=n,
        mode=str(info.get("mode", summary.mode if summary else "unknown")),
        name=str(info.get("name", summary.name if summary else run_dir.name)),
        params=params,
        poses=poses,
        agents=agents,
        deliveries=deliveries,
        metrics=_table(by_kind.get("metric", []), METRIC_COLUMNS),
        timing=_table(by_kind.get("timing", []), TIMING_COLUMNS),
        rejected=_rejected(by_kind.get("rejected", [])),
        failsafe=_table(by_kind.get("failsafe", []), FAILSAFE_COLUMNS),
        lost=_table(by_kind.get("lost", []), LOST_COLUMNS),
        sampling=_sampling(info),
    )


def _sampling(info: Mapping[str, Any]) -> LogPolicy:
    """The log's decimation, from its run record (a malformed entry: every record)."""
    log = info.get("log")
    if not isinstance(log, Mapping):
        return FULL_LOG
    state, decisions = _number(log.get("state_every")), _number(log.get("decisions_every"))
    if state is None or decisions is None or state < 1 or decisions < 1:
        return FULL_LOG
    return LogPolicy(int(state), int(decisions))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _robot_count(
    info: Mapping[str, Any],
    summary: Summary | None,
    poses: Sequence[Mapping[str, Any]],
    agents: Sequence[Mapping[str, Any]],
) -> int:
    n = info.get("n")
    if isinstance(n, int) and not isinstance(n, bool) and n >= 0:
        return n
    if summary is not None:
        return summary.n
    for record in (*poses[:1], *agents[:1]):
        for value in record.values():
            if isinstance(value, list):
                return len(value)
    return 0


def _params(info: Mapping[str, Any], summary: Summary | None) -> dict[str, float]:
    out: dict[str, float] = {}
    given = msgspec.structs.asdict(summary.params) if summary is not None else None
    for source in (given, info.get("params")):
        if isinstance(source, Mapping):
            for key, value in source.items():
                number = _number(value)
                if number is not None:
                    out[str(key)] = number
    return out


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def _floats(values: Any, length: int | None = None) -> np.ndarray | None:
    """A list of numbers (None -> NaN, bool -> 0/1) as floats; None if it is not one."""
    if not isinstance(values, list) or (length is not None and len(values) != length):
        return None
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        pass
    out = np.empty(len(values), dtype=np.float64)
    for i, v in enumerate(values):
        if v is None:
            out[i] = math.nan
        elif isinstance(v, bool | int | float):
            out[i] = float(v)
        else:
            return None
    return out


def _time(record: Mapping[str, Any]) -> float:
    value = _number(record.get("t"))
    return math.nan if value is None else value


def _step(record: Mapping[str, Any]) -> float:
    value = _number(record.get("k"))
    return math.nan if value is None else value


def _poses(records: Sequence[Mapping[str, Any]], n: int) -> tuple[Poses, int]:
    t, k, xy = [], [], []
    bad = 0
    for record in records:
        x, y = _floats(record.get("x"), n), _floats(record.get("y"), n)
        if x is None or y is None:
            bad += 1
            continue
        t.append(_time(record))
        k.append(_step(record))
        xy.append(np.column_stack((x, y)))
    positions = np.stack(xy) if xy else np.zeros((0, n, 2))
    return Poses(np.asarray(t, dtype=float), np.asarray(k, dtype=float), positions), bad


def _agents(records: Sequence[Mapping[str, Any]], n: int) -> tuple[AgentSeries, int]:
    names: list[str] = [f for f in AGENT_FIELDS if any(f in r for r in records)]
    for record in records:
        for key, value in record.items():
            if key not in _RECORD_META and key not in names and isinstance(value, list):
                names.append(key)
    kept = []
    bad = 0
    for record in records:
        row = {name: _floats(record[name], n) for name in names if name in record}
        if any(v is None for v in row.values()):
            bad += 1
            continue
        kept.append((record, row))
    values = {name: np.full((len(kept), n), math.nan) for name in names}
    for s, (_, row) in enumerate(kept):
        for name, v in row.items():
            values[name][s] = v
    values = {name: v for name, v in values.items() if not np.all(np.isnan(v))} if kept else {}
    t = np.asarray([_time(r) for r, _ in kept], dtype=float)
    k = np.asarray([_step(r) for r, _ in kept], dtype=float)
    return AgentSeries(t, k, values), bad


def _deliveries(records: Sequence[Mapping[str, Any]]) -> tuple[pd.DataFrame, int]:
    kept: list[Mapping[str, Any]] = []
    ids: dict[str, list[np.ndarray]] = {"sender": [], "receiver": [], "outcome": []}
    extra: dict[str, list[np.ndarray | None]] = {"seq": [], "delay": []}
    bad = 0
    for record in records:
        sender = _ids_of(record.get("sender"))
        if sender is None:
            bad += 1
            continue
        m = len(sender)
        receiver, outcome = _ids_of(record.get("receiver"), m), _ids_of(record.get("outcome"), m)
        if receiver is None or outcome is None:
            bad += 1
            continue
        kept.append(record)
        for name, values in (("sender", sender), ("receiver", receiver), ("outcome", outcome)):
            ids[name].append(values)
        for name in extra:
            extra[name].append(_floats(record.get(name), m))
    if not kept:
        return _empty(DELIVERY_COLUMNS), bad
    lengths = [len(v) for v in ids["sender"]]
    columns: dict[str, np.ndarray] = {
        "t": np.repeat(np.array([_time(r) for r in kept]), lengths),
        "k": np.repeat(np.array([_step(r) for r in kept]), lengths),
    }
    for name, parts in ids.items():
        columns[name] = np.concatenate(parts)
        parts.clear()  # a large log's decisions: let the pieces go as the columns grow
    for name, maybe in extra.items():
        if all(v is None for v in maybe):  # not logged (lockstep): one column of NaN
            columns[name] = np.full(len(columns["sender"]), math.nan)
        else:
            columns[name] = np.concatenate(
                [v if v is not None else np.full(m, math.nan) for v, m in zip(maybe, lengths,
                                                                             strict=True)]
            )  # fmt: skip
    # an extra copy (a duplicate) is neither a decision about a message nor a loss
    real = columns["outcome"] != DUPLICATE
    if not real.all():
        columns = {c: v[real] for c, v in columns.items()}
    columns["delivered"] = columns["outcome"] == DELIVERED
    return pd.DataFrame(columns, copy=False), bad


def _ids_of(values: Any, length: int | None = None) -> np.ndarray | None:
    """A list of ints as int64 (a missing one: -1); None if it is not a list of numbers."""
    if isinstance(values, list) and (length is None or len(values) == length):
        try:
            return np.asarray(values, dtype=np.int64)
        except (TypeError, ValueError, OverflowError):
            pass
    floats = _floats(values, length)
    return None if floats is None else np.nan_to_num(floats, nan=-1.0).astype(np.int64)


def _rejected(records: Sequence[Mapping[str, Any]]) -> pd.DataFrame:
    rows = []
    for record in records:
        reasons = record.get("reasons")
        if isinstance(reasons, Mapping):
            for reason, count in reasons.items():
                number = _number(count)
                if number is not None:
                    rows.append((_time(record), str(reason), number))
    return pd.DataFrame(rows, columns=list(REJECTED_COLUMNS))


def _table(records: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> pd.DataFrame:
    """The records as rows of the named columns.

    Numbers become floats (missing: NaN), a `reason` text, `formed` a bool (missing: False).
    """
    rows = [{c: record.get(c) for c in columns} for record in records]
    frame = pd.DataFrame(rows, columns=list(columns))
    for column in frame.columns:
        if column == "reason":
            frame[column] = frame[column].map(lambda v: "" if v is None else str(v))
        elif column == "formed":
            frame[column] = frame[column].map(_truthy).astype(bool)
        else:
            frame[column] = pd.to_numeric(frame[column], errors="coerce").astype(float)
    return frame


def _empty(columns: Sequence[str]) -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=float) for c in columns})


# --------------------------------------------------------------------------- derived


def pose_frame(run: Run) -> pd.DataFrame:
    """The poses as a long frame: t, k, robot, x, y (m)."""
    frames, n = len(run.poses), run.n
    return pd.DataFrame(
        {
            "t": np.repeat(run.poses.t, n),
            "k": np.repeat(run.poses.k, n),
            "robot": np.tile(np.arange(n), frames),
            "x": run.poses.xy[:, :, 0].ravel(),
            "y": run.poses.xy[:, :, 1].ravel(),
        }
    )


def agents_frame(run: Run) -> pd.DataFrame:
    """The coordination variables as a long frame: t, k, robot, and one column each."""
    steps, n = len(run.agents), run.n
    data: dict[str, np.ndarray] = {
        "t": np.repeat(run.agents.t, n),
        "k": np.repeat(run.agents.k, n),
        "robot": np.tile(np.arange(n), steps),
    }
    for name, values in run.agents.values.items():
        data[name] = values.ravel()
    return pd.DataFrame(data)


def stage_times(run: Run) -> StageTimes:
    """When the first robot, and every robot, entered stage two, and when it formed."""
    first = every = None
    stage = run.agents.get("stage")
    if stage is not None and len(stage):
        in_two = stage == STAGE_RECTANGLE
        any_two, all_two = in_two.any(axis=1), in_two.all(axis=1)
        if any_two.any():
            first = float(run.agents.t[int(np.argmax(any_two))])
        if all_two.any():
            every = float(run.agents.t[int(np.argmax(all_two))])
    formed = run.summary.time_to_form if run.summary is not None else None
    if formed is None and not run.metrics.empty:
        hits = run.metrics["t"][run.metrics["formed"]]
        formed = float(hits.iloc[0]) if len(hits) else None
    return StageTimes(first, every, formed)


def consensus_K(run: Run) -> int | None:
    """K̄: the summary's, else the last record's K if every robot holds the same."""
    if run.summary is not None and run.summary.K is not None:
        return run.summary.K
    final = run.agents.final("K")
    if final is not None and len(final) and np.all(final == final[0]) and np.isfinite(final[0]):
        return int(final[0])
    return None


def final_fit(run: Run) -> LatticeFit | None:
    """The lattice fitted to the last pose (row length K̄, or the most common K).

    None when there is no pose, no K, or no spacing in the run's parameters.
    """
    s1, s2 = run.params.get("s1"), run.params.get("s2")
    if not len(run.poses) or s1 is None or s2 is None or run.n < 1:
        return None
    K = consensus_K(run)
    final = run.agents.final("K")
    if K is None and final is not None and np.isfinite(final).any():
        K = int(Counter(final[np.isfinite(final)].astype(int)).most_common(1)[0][0])
    if K is None:
        return None
    try:
        shift = LATTICES.get(run.law, 0.0)
        return fit_lattice(run.poses.xy[-1], s1, s2, min(max(K, 1), run.n), shift=shift)
    except ValueError:
        return None


def final_rows(run: Run) -> list[int]:
    """Robots per row at the end, from the robots' own row numbers xi (first row first)."""
    xi = run.agents.final("xi")
    if xi is None or not np.isfinite(xi).any():
        return []
    counts = Counter(int(v) for v in xi[np.isfinite(xi)])
    return [counts[r] for r in sorted(counts)]


def message_counts(run: Run, bin_width: float | None = None) -> pd.DataFrame:
    """Delivery decisions per time bin.

    Columns: t (bin start, s), width (s), delivered, dropped, rejected. A record at
    time t counts for the sampling period [t, t + T); the last bin is cut at the end
    of the last period, so count / width is a rate in every bin.

    Args:
        run: the run.
        bin_width: s; default about 1/MESSAGE_BINS of the span, a whole number of T.

    Returns:
        One row per bin; `rejected` counts the increase of the cumulative rejected
        counts within the bin (0 when the log has no `rejected` records). A log that
        kept the decisions of every m-th period only (`Run.sampling`) has bins of a
        whole number of m periods and its counts scaled by m: estimates.
    """
    d = run.deliveries
    times = [d["t"].dropna()] if not d.empty else []
    if not run.rejected.empty:
        times.append(run.rejected["t"].dropna())
    if not times or all(s.empty for s in times):
        return pd.DataFrame(columns=["t", "width", "delivered", "dropped", "rejected"], dtype=float)
    lo = min(float(s.min()) for s in times if not s.empty)
    every = run.sampling.decisions_every
    end = max(float(s.max()) for s in times if not s.empty) + (run.T or 0.0) * every
    width = bin_width or _bin_width(end - lo, run.T * every if run.T else None)
    starts = lo + width * np.arange(max(1, math.ceil((end - lo) / width - BIN_EDGE_NUDGE)))
    out = pd.DataFrame({"t": starts, "width": np.minimum(starts + width, end) - starts})
    out.loc[out["width"] <= 0.0, "width"] = width  # a log of one instant (T unknown)
    if not d.empty:
        index = _bin_index(d["t"].to_numpy(), lo, width, len(out))
        ok = d["delivered"].to_numpy(dtype=bool)
        out["delivered"] = np.bincount(index[ok], minlength=len(out)) * every
        out["dropped"] = np.bincount(index[~ok], minlength=len(out)) * every
    else:
        out["delivered"] = out["dropped"] = 0
    out["rejected"] = 0.0
    if not run.rejected.empty:
        total = run.rejected.groupby("t")["count"].sum().sort_index()
        increase = total.diff().fillna(total.iloc[0]).clip(lower=0.0)
        index = _bin_index(increase.index.to_numpy(dtype=float), lo, width, len(out))
        out["rejected"] = np.bincount(index, weights=increase.to_numpy(), minlength=len(out))
    return out


def _bin_width(span: float, period: float | None) -> float:
    """About MESSAGE_BINS bins over `span` s, a whole number of sampling periods wide."""
    width = max(span / MESSAGE_BINS, 1e-9)
    if period is not None and period > 0:
        width = period * max(1, math.ceil(width / period - 1e-9))
    return width


def _bin_index(t: np.ndarray, lo: float, width: float, bins: int) -> np.ndarray:
    # the small nudge keeps a time on a bin edge (k T for a whole k) in the bin it starts
    index = np.floor((np.nan_to_num(t, nan=lo) - lo) / width + BIN_EDGE_NUDGE)
    return np.clip(index.astype(int), 0, bins - 1)


def link_loss(run: Run) -> pd.DataFrame:
    """Per directed link: sender, receiver, decisions, dropped, loss (dropped share)."""
    d = run.deliveries
    if d.empty:
        return pd.DataFrame(columns=["sender", "receiver", "decisions", "dropped", "loss"])
    grouped = d.assign(dropped=~d["delivered"]).groupby(["sender", "receiver"])
    out = grouped.agg(decisions=("dropped", "size"), dropped=("dropped", "sum")).reset_index()
    out["loss"] = out["dropped"] / out["decisions"]
    return out


def message_totals(run: Run) -> dict[str, Any]:
    """sent, delivered, dropped, rejected (total) and rejected_reasons (reason -> count).

    From summary.json's "messages" where present, else counted from the log (sent is then
    unknown: None).
    """
    messages = run.summary.messages if run.summary is not None else None
    out: dict[str, Any] = {"sent": None, "delivered": None, "dropped": None, "rejected": None}
    reasons: dict[str, float] = {}
    if not run.rejected.empty:
        last = run.rejected.sort_values("t").groupby("reason")["count"].last()
        reasons = {str(k): float(v) for k, v in last.items()}
    if messages is not None:
        out["sent"], out["delivered"], out["dropped"] = (
            float(messages.sent), float(messages.delivered), float(messages.dropped)
        )
        reasons = dict(messages.rejected)
        out["rejected"] = float(sum(reasons.values()))
    if out["delivered"] is None and not run.deliveries.empty:  # scaled if decimated
        every = run.sampling.decisions_every
        out["delivered"] = float(run.deliveries["delivered"].sum()) * every
        out["dropped"] = float((~run.deliveries["delivered"]).sum()) * every
    if out["rejected"] is None and reasons:
        out["rejected"] = float(sum(reasons.values()))
    out["rejected_reasons"] = reasons
    return out


def overview(run: Run) -> list[tuple[str, str]]:
    """The run at a glance, as (label, value) rows for a table.

    Taken from summary.json where present, else worked out from the log (a killed run).
    """
    s = run.summary
    times = stage_times(run)
    rows: list[tuple[str, str]] = [
        ("run", f"{run.name} ({run.path})"),
        ("mode", run.mode),
        ("robots", str(run.n)),
        ("log", run.log.describe()),
    ]
    if not run.sampling.full:
        rows.append(
            (
                "log sampling (run.log)",
                f"poses and variables every {run.sampling.state_every} periods, delivery "
                f"decisions and timing every {run.sampling.decisions_every}",
            )
        )
    if s is None:
        rows.append(("summary.json", "absent: the run did not finish (values below from the log)"))
    if run.rectangle:
        K = consensus_K(run)
        rows.append(("consensus K̄", str(K) if K is not None else "not reached"))
    else:
        rows.append(("law", run.law))
    formed = s.formed if s is not None else None
    if formed is None and not run.metrics.empty:
        formed = bool(run.metrics["formed"].iloc[-1])
    formed_at = f", first at t = {times.formed:.1f} s" if times.formed is not None else ""
    if formed is not None:
        what = (
            "formed (Definition 2.1, mirror images and any φ̄ accepted)"
            if run.rectangle
            else "formed (the law's own metric)"
        )
        rows.append((what, ("yes" if formed else "no") + formed_at))
    strict = s.formed_strict if s is not None else None
    if strict is not None:
        rows.append(
            ("formed_strict ((2) as printed, φ̄ in [0, π))", "yes" if strict else "no, at the end")
        )
    own_rows = final_rows(run)
    if own_rows:
        rows.append(("rows (robots' own ξ at the end)", ", ".join(str(r) for r in own_rows)))
    error = s.formation_error if s is not None else None
    if error is None and not run.metrics.empty:
        error = _number(run.metrics["error"].iloc[-1])
    if error is not None:
        tol = s.formed_tolerance if s is not None else None
        rows.append(
            ("formation error", f"{error:.4g} m" + (f" (tolerance {tol:g} m)" if tol else ""))
        )
    final_time = s.final_time if s is not None else None
    if final_time is None and len(run.poses):
        final_time = float(run.poses.t[-1])
    if final_time is not None:
        steps = s.steps if s is not None else run.end.get("steps") if run.end else None
        rows.append(
            ("simulated time", f"{final_time:.1f} s" + (f" ({steps} steps)" if steps else ""))
        )
    reason = s.stop_reason if s is not None else run.end.get("reason") if run.end else None
    rows.append(("stopped by", str(reason) if reason else "nothing: the log has no end record"))
    if times.first_stage_two is not None:
        every = f"{times.all_stage_two:.1f} s" if times.all_stage_two is not None else "never"
        rows.append(
            ("stage two", f"first robot at t = {times.first_stage_two:.1f} s, all at {every}")
        )
    totals = message_totals(run)
    parts = [
        f"{key} {_count(totals[key])}"
        for key in ("sent", "delivered", "dropped", "rejected")
        if totals[key] is not None
    ]
    if totals["rejected_reasons"]:
        reasons = ", ".join(f"{k}: {_count(v)}" for k, v in totals["rejected_reasons"].items())
        parts.append(f"(rejected by reason: {reasons})")
    if parts:
        rows.append(("messages", ", ".join(parts)))
    if not run.failsafe.empty:
        rows.append(("failsafe events", str(len(run.failsafe))))
    if not run.lost.empty:
        robots = ", ".join(str(int(a)) for a in run.lost["agent"].dropna().unique())
        rows.append(("robots lost (liveliness)", robots or str(len(run.lost))))
    if s is not None and s.connected is False:
        rows.append(("connectivity", f"lost at t = {s.disconnected_at} s"))
    return rows


def _count(value: Any) -> str:
    number = _number(value)
    if number is None:
        return str(value)
    return f"{int(number):,}" if float(number).is_integer() else f"{number:g}"


# --------------------------------------------------------------------------- sweeps


def is_sweep_dir(path: str | os.PathLike[str]) -> bool:
    """Whether `path` holds a results table or run directories with summary.json."""
    p = Path(path)
    if not p.is_dir():
        return False
    if (p / RESULTS_JSONL).is_file() or (p / RESULTS_CSV).is_file():
        return True
    return any(child.is_dir() and (child / SUMMARY_NAME).is_file() for child in p.iterdir())


def load_sweep(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read a sweep directory into a frame, one row per case.

    The sources, first found wins: `results.jsonl` (one JSON object per line; a torn
    or bad line is skipped), `results.csv`, else every directory below `path` holding
    a summary.json (its scalar fields, `params.*` as bare names, `messages.*`, and the
    flattened `[faults]`, `[clocks]`, `[swarm]`, `[run]` keys of its config.toml).

    The frame always has the columns `case`, `formed` (bool) and `time_to_form` (s,
    NaN when not formed).

    Args:
        path: the sweep directory.

    Returns:
        The cases.

    Raises:
        ExperimentError: the directory does not exist or holds no cases at all.
    """
    p = Path(path)
    if not p.is_dir():
        raise ExperimentError(f"{p}: no such sweep directory")
    if (p / RESULTS_JSONL).is_file():
        frame = pd.json_normalize(_read_jsonl(p / RESULTS_JSONL))
    elif (p / RESULTS_CSV).is_file():
        try:
            frame = pd.read_csv(p / RESULTS_CSV)
        except (OSError, ValueError, pd.errors.ParserError) as exc:
            raise ExperimentError(f"{p / RESULTS_CSV}: cannot read it: {exc}") from exc
    else:
        frame = pd.DataFrame([_case_row(d) for d in sorted(p.rglob(SUMMARY_NAME)) if d.parent != p])
    if frame.empty:
        raise ExperimentError(
            f"{p}: no cases: neither {RESULTS_JSONL}, {RESULTS_CSV} nor run directories "
            f"with {SUMMARY_NAME}"
        )
    return _tidy_sweep(frame)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read it: {exc}") from exc
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def _case_row(summary_path: Path) -> dict[str, Any]:
    run_dir = summary_path.parent
    # the keys the run wrote, nulls included, if they are a Summary's
    summary = _read_json(summary_path) if read_summary(summary_path) is not None else {}
    row: dict[str, Any] = {"case": run_dir.name}
    for key, value in summary.items():
        if key == "params" and isinstance(value, Mapping):
            row.update({str(k): v for k, v in value.items()})
        elif key == "messages" and isinstance(value, Mapping):
            for k, v in value.items():
                row[f"messages.{k}"] = sum(v.values()) if isinstance(v, Mapping) else v
        elif key == "rows" and isinstance(value, list):
            row["rows"] = "-".join(str(v) for v in value)
        elif isinstance(value, str | int | float | bool) or value is None:
            row[key] = value
    try:
        config = tomllib.loads((run_dir / CONFIG_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        config = {}
    for section in ("swarm", "run", "faults", "clocks"):
        table = config.get(section)
        if isinstance(table, Mapping):
            for k, v in table.items():
                if isinstance(v, str | int | float | bool):
                    row[f"{section}.{k}"] = v
    return row


def _tidy_sweep(frame: pd.DataFrame) -> pd.DataFrame:
    frame = frame.copy()
    frame.columns = [str(c) for c in frame.columns]
    renames = {c: c.removeprefix("params.") for c in frame.columns if c.startswith("params.")}
    renames = {c: bare for c, bare in renames.items() if bare not in frame.columns}
    frame = frame.rename(columns=renames)
    if "case" not in frame.columns:
        frame.insert(0, "case", frame["index"] if "index" in frame.columns else range(len(frame)))
    if "formed" not in frame.columns:
        frame["formed"] = False
    frame["formed"] = frame["formed"].map(_truthy).astype(bool)
    if "time_to_form" not in frame.columns:
        frame["time_to_form"] = math.nan
    frame["time_to_form"] = pd.to_numeric(frame["time_to_form"], errors="coerce")
    return frame


def _truthy(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    try:
        return bool(value) and not (isinstance(value, float) and math.isnan(value))
    except (TypeError, ValueError):
        return False


def sweep_parameter(frame: pd.DataFrame) -> str | None:
    """The column a sweep most likely varies, or None if nothing varies.

    The first of SWEEP_PARAMETERS that varies, else any other numeric column that does.
    """
    candidates = [c for c in SWEEP_PARAMETERS if c in frame.columns]
    candidates += [
        c
        for c in frame.columns
        if c not in candidates
        and c not in SWEEP_OUTCOMES
        and c != "case"
        and not c.startswith("messages.")
        and pd.api.types.is_numeric_dtype(frame[c])
        and not pd.api.types.is_bool_dtype(frame[c])
    ]
    for column in candidates:
        values = pd.to_numeric(frame[column], errors="coerce")
        if values.notna().any() and values.nunique(dropna=True) > 1:
            return column
    return None


def success_table(frame: pd.DataFrame, by: str | None = None) -> pd.DataFrame:
    """Success rate per value of a sweep parameter, with its 95 % Wilson interval.

    Args:
        frame: a sweep, from `load_sweep`.
        by: the parameter column; None groups every case together. A numeric parameter
            with more than MAX_SWEEP_GROUPS distinct values is binned into SWEEP_BINS.

    Returns:
        One row per group: group (value or bin), x (its numeric centre, NaN if none),
        cases, formed, rate, lo, hi, and median_time_to_form (s, over formed cases).
    """
    if by is None:
        groups = pd.Series(["all cases"] * len(frame), index=frame.index)
    else:
        values = pd.to_numeric(frame[by], errors="coerce")
        if values.nunique(dropna=True) > MAX_SWEEP_GROUPS:
            groups = pd.cut(values, bins=SWEEP_BINS)
        else:
            groups = values if values.notna().all() else frame[by].astype(str)
    rows = []
    for group, cases in frame.groupby(groups, observed=True, sort=True):
        k, m = int(cases["formed"].sum()), len(cases)
        lo, hi = wilson_interval(k, m)
        x = group.mid if isinstance(group, pd.Interval) else _number(group)
        ttf = cases.loc[cases["formed"], "time_to_form"].dropna()
        rows.append(
            {
                "group": group,
                "x": math.nan if x is None else x,
                "cases": m,
                "formed": k,
                "rate": k / m,
                "lo": lo,
                "hi": hi,
                "median_time_to_form": float(ttf.median()) if len(ttf) else math.nan,
            }
        )
    return pd.DataFrame(rows)
