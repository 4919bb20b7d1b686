"""Experiment configuration: the TOML schema, its validation, ``--set`` overrides and output.

A config file looks like this (every key but ``swarm.n`` is optional)::

    name = "paper-fig2"   # default: the file's stem
    seed = 7              # int >= 0, default 0

    [swarm]
    n = 5                 # number of robots, int >= 1 (required)
    K0 = [1, 5]           # inclusive range of the random initial K_i (default [1, n])
    # K_init = [...]      # explicit initial K_i, n ints in 1..n (overrides K0)
    area = [10.0, 10.0]   # [width, height] of the box of random initial positions (metres)
    # density = 0.37      # robots/m^2: a square box of n / density m^2 (instead of area)
    # positions = [...]   # explicit initial positions, n [x, y] pairs (overrides area)
    # headings = [...]    # explicit initial headings, n floats in [0, pi) (default random)

    [params]              # s1, s2, r, T, v0, vmax (metres, seconds, m/s)
    [run]                 # mode, duration, stop_when_formed, speed, metric_period,
                          # step_timeout, start_timeout, engine,
                          # log, log_budget, log_every, decisions_every,
                          # agents_per_process
    [agent]               # settle_steps, settle_tol, phi_tol, cross_tol,
                          # variant, ttl, extrapolate, dedup, gain, keep_count,
                          # pose_weight, anchor, gamma, row_change,
                          # keep_connected, link_margin, agreement, relay_ahead,
                          # fold, engine, hold, rejoin
    [faults]              # loss, delay, jitter, delay_dist, duplicate, reorder, pose_noise
    [faults.burst]        # p, r, h, k: Gilbert-Elliott burst loss (optional sub-table)
    [[faults.events]]     # kind, at, robots, restart_after, duration (one table per event)
    [clocks]              # skew, jitter, phase

The dataclasses below document every key, its default and its valid range. Faults and
clock imperfections need asynchronous timing: under ``run.mode = "lockstep"`` every
``[faults]`` key but ``delay_dist``, ``clocks.skew`` and ``clocks.jitter`` must keep its
default and ``clocks.phase`` must be ``"aligned"`` (the ``[agent]`` section is free).
:func:`load_config` reads a file, applies ``--set KEY=VALUE`` overrides and validates;
any problem raises :class:`~experiments.errors.ConfigError`, whose one-line message
names the file, the key, what was expected and what was found.
:func:`config_to_toml` writes the fully resolved config back as TOML that
:func:`load_config` reads to an equal :class:`Config`.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING as MISSING_FIELD
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import UnionType
from typing import Any, Final, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import msgspec
import msgspec.inspect
import tomli_w
from msgspec import Struct

from zenform.agents.controller import Variant as RobotVariant
from zenform.agents.law import (
    Agreement,
    Anchor,
    Fold,
    Gamma,
    LawParams,
    RowChange,
)
from zenform.agents.lawload import SPEC
from zenform.agents.ranges import (
    FLOAT_MAX,
    BelowHalf,
    BelowOne,
    Count,
    Fraction,
    InsideHalf,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    Probability,
)
from zenform.experiments.errors import MISSING, ConfigError
from zenform.experiments.run.laws import (
    LATTICES,
    RECTANGLE,
    SPEC_EXPECTED,
    check_values,
    default_s2,
    is_lattice,
    load_law,
)

__all__ = [
    "OVERRIDE_FILE",
    "AgentConfig",
    "BurstConfig",
    "ClocksConfig",
    "Config",
    "FaultEvent",
    "FaultsConfig",
    "ParamsConfig",
    "RunConfig",
    "SwarmConfig",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "config_to_toml",
    "load_config",
    "parse_override",
    "toml_value",
]

OVERRIDE_FILE: Final = "--set"
"""The ``file`` of a :class:`ConfigError` caused by a ``--set`` override itself."""

Mode = Literal["lockstep", "async"]
Engine = Literal["fast", "reference"]
LogLevel = Literal["budget", "full"]
Phase = Literal["aligned", "random"]
Variant = Literal["paper", "robust"]
DelayDist = Literal["uniform", "normal", "pareto"]
EventKind = Literal["kill", "pause", "partition"]

_MODES: Final[tuple[Mode, ...]] = ("lockstep", "async")
_ENGINES: Final[tuple[Engine, ...]] = ("fast", "reference")
_LOG_LEVELS: Final[tuple[LogLevel, ...]] = ("budget", "full")
_PHASES: Final[tuple[Phase, ...]] = ("aligned", "random")
_VARIANTS: Final[tuple[Variant, ...]] = ("paper", "robust")
_DELAY_DISTS: Final[tuple[DelayDist, ...]] = ("uniform", "normal", "pareto")
_EVENT_KINDS: Final[tuple[EventKind, ...]] = ("kill", "pause", "partition")


# --------------------------------------------------------------------------- sections


class SwarmConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[swarm]`` section: the robots and their initial state.

    Attributes:
        n: Number of robots (int >= 1; required).
        K0: Inclusive range ``(lo, hi)`` the random initial K_i are drawn from,
            ``1 <= lo <= hi <= n`` (default ``(1, n)``).
        K_init: Explicit initial K_i, exactly ``n`` ints in ``1..n``; overrides ``K0``.
            ``None`` when absent.
        area: ``(width, height)`` in metres of the box the random initial positions are
            drawn from (floats > 0; default ``(10.0, 10.0)``).
        density: Robots per square metre of the start (float > 0), instead of ``area``:
            the box is then the square of side √(n / density), so that a ``--set
            swarm.n=...`` keeps the density. ``None`` when absent; giving it with
            ``area`` is an error.
        positions: Explicit initial positions, exactly ``n`` ``(x, y)`` pairs of finite
            floats in metres; overrides ``area``. ``None`` when absent. Their r-disk
            connectivity is checked by the world, not here.
        headings: Explicit initial headings Θ_i(0) = ψ_i(0), exactly ``n`` floats in
            ``[0, π)`` radians. ``None`` (random headings) when absent.
    """

    n: Count
    K0: tuple[int, int]
    K_init: tuple[int, ...] | None = None
    area: tuple[float, float] = (10.0, 10.0)
    positions: tuple[tuple[float, float], ...] | None = None
    headings: tuple[float, ...] | None = None
    density: PositiveFloat | None = None


class ParamsConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[params]`` section: parameters of the control law (metres, seconds, m/s).

    Attributes:
        s1: Spacing along a line (> 0; default 1.0).
        s2: Spacing between lines (> 0; default 1.0).
        r: Communication (r-disk) radius (> max(s1, s2): neighbours in the finished
            lattice must hear each other; default 4.0).
        T: Control period in seconds (> 0; default 0.1).
        v0: Cruise speed (>= 0 and < ``vmax``; default 0.2).
        vmax: Maximum speed (> 0 and > ``v0``; default 2.0).
    """

    s1: PositiveFloat = 1.0
    s2: PositiveFloat = 1.0
    r: PositiveFloat = 4.0
    T: PositiveFloat = 0.1
    v0: NonNegativeFloat = 0.2
    vmax: PositiveFloat = 2.0


class RunConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[run]`` section: how the experiment is run.

    Attributes:
        mode: ``"lockstep"`` (synchronous simulation) or ``"async"`` (default
            ``"lockstep"``).
        duration: Simulated seconds to run at most (> 0; default 600.0).
        stop_when_formed: Stop as soon as the formation is formed (default ``True``).
        speed: Wall-clock speed multiplier of async runs (> 0; default 1.0).
        metric_period: Simulated seconds between evaluations of the formation error
            (> 0; default 1.0).
        step_timeout: Wall-clock seconds the world waits for every robot in one lockstep
            phase, and for a robot's liveliness in async runs, before it stops the run
            naming the missing ids (> 0; default 10.0).
        start_timeout: Wall-clock seconds to wait for every process to come up
            (> 0; default 60.0).
        engine: What runs ``zenform sim``: ``"fast"`` (compiled with numba, the same
            run bit for bit) or ``"reference"`` (``agents.law.step``, the readable
            specification); default ``"fast"``. ``zenform launch``'s robots run
            ``agent.engine``'s.
        log: How much of the periodic records (poses, variables, delivery decisions,
            timing) the run log keeps: ``"budget"`` (default) keeps every one if the
            run's estimated log fits ``log_budget``, else every m-th period of each
            stream, m as small as fits (every record for n <= 30 and 600 s; at
            n = 1000 for 2,000 s poses every 11 periods, decisions every 37, or 118 in
            async mode); ``"full"`` keeps every record.
        log_budget: Target size of the log of a run of ``duration`` seconds under
            ``log = "budget"``, in MB (10**6 bytes; > 0; default 200.0). An estimate
            from n, duration and the neighbours in range, not a hard cap.
        log_every: Periods T between the kept ``pose``/``agents`` records (int >= 0;
            default 0 = as ``log`` decides); a value >= 1 overrides ``log``.
        decisions_every: Periods T between the kept ``deliveries`` records and robot
            samples between the kept ``timing`` records (int >= 0; default 0 = as ``log``
            decides); a value >= 1 overrides ``log``.
        agents_per_process: Robots hosted by each agent process of ``zenform launch``
            (int in [1, swarm.n]; default 1: one OS process per robot). With k > 1 the
            launcher starts ceil(n / k) processes, robots 0..k-1 in the first; each
            robot is still its own agent with its own Zenoh session, login, token,
            clock and log, and a process that dies (or that the nemesis kills or
            pauses) takes all its robots: kill and pause events that strike one
            process must then not overlap in time unless they are the same outage.
    """

    mode: Mode = "lockstep"
    duration: PositiveFloat = 600.0
    stop_when_formed: bool = True
    speed: PositiveFloat = 1.0
    metric_period: PositiveFloat = 1.0
    step_timeout: PositiveFloat = 10.0
    start_timeout: PositiveFloat = 60.0
    engine: Engine = "fast"
    log: LogLevel = "budget"
    log_budget: PositiveFloat = 200.0
    log_every: NonNegativeInt = 0
    decisions_every: NonNegativeInt = 0
    agents_per_process: Count = 1


_LAW: Final = {f.name: f.default for f in fields(LawParams) if f.default is not MISSING_FIELD}
_ROBOT: Final = RobotVariant()  # the robust robot's options, as it defaults them


class AgentConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[agent]`` section: the agent's variant and its "line formed" detector.

    Tolerances of lengths are fractions of ``params.s1``. Under ``variant = "paper"``
    the keys ``ttl``, ``extrapolate``, ``dedup`` and ``gain`` are not used.

    Attributes:
        settle_steps: Consecutive steps the criteria must hold (int >= 1; default 10).
        settle_tol: Largest per-step displacement counted as settled, as a fraction of
            s1 (> 0; default 0.002).
        phi_tol: Largest heading disagreement in radians (> 0; default 1e-4).
        cross_tol: Largest cross-line offset, as a fraction of s1 (in (0, 0.5);
            default 0.1).
        variant: ``"paper"`` (the control law exactly as published) or ``"robust"``
            (tolerates lost, late, duplicate and stale messages); default ``"robust"``.
        ttl: Robust variant: control periods a neighbour's last message is kept after it
            was received (int >= 1; default 20: it rides out runs of lost messages).
        extrapolate: Robust variant: carry a stale neighbour position forward with the
            velocity the sender broadcast (default ``True``).
        dedup: Robust variant: drop old and duplicate messages by their sequence number
            (default ``True``).
        gain: Robust variant: the gain κ on the corrections (in (0, 1]; default 1.0, the
            paper's deadbeat gain; below 1 damps overshoot on late messages, forms slower).
        keep_count: Robust variant: a robot that counted its ID N in stage one keeps it
            while its calm flickers, rather than dropping it to 0 (default ``True``).
        pose_weight: Robust variant: the weight of each sensed pose against dead
            reckoning from the robot's own commands (in (0, 1]; default 0.3; 1 trusts
            every pose fully, as the paper's robot does).
        anchor: Which arrival in a row of stage two anchors it: ``"newest"`` or
            ``"first"`` (docs/algorithm.md, "Readings"; default: ``"first"``, the text's,
            for the paper variant, ``"newest"`` for the robust one).
        gamma: Whose offset an anchor keeps s2 from: the robot of the row above nearest
            ``"along"`` the row or ``"across"`` it (default: ``"across"``, the text's,
            for the paper variant, ``"along"`` for the robust one).
        row_change: A robot moves down a row when its target passes the
            ``"downstream"`` side line, or ``"both"`` ((22) as printed; default
            ``"downstream"``).
        keep_connected: Robust variant: limit each step so that no link of the Gabriel
            graph of the neighbours can stretch past ``params.r`` (default ``True``;
            docs/algorithm.md, "Keeping the swarm connected").
        link_margin: Robust variant, with keep_connected: how far inside r/2 of a kept
            link's midpoint a robot stays, in units of vmax T (the travel of one period;
            >= 0; default 1.0). At most a quarter of what r leaves beyond the lattice's
            longest link within r (its diagonal, else its sides) is used, so that the
            lattice's own links always fit.
        agreement: Robust variant: how a row agrees: ``"average"`` (the paper's
            averages, (7)-(8) and (12)-(14)), ``"chain"`` (phi by min-consensus, each
            robot s1 from its upstream neighbour; docs/algorithm.md, "Faster agreement
            along a row") or ``"push"`` (phi by min-consensus; a line robot steps to s1
            past its left neighbour or s1 before its right one, whichever is farther;
            docs/algorithm.md, "A line that is pushed, not diffused"); default
            ``"push"``.
        relay_ahead: Robust variant: a robot relaying the side robots' positions passes
            on their offset from where its own step takes it, less the formation's drift,
            instead of from where it stood (default ``True``; docs/algorithm.md, "How a
            robot far from z_1 or z_K̄ knows W1, W2").
        engine: What runs the law in each robot's process of ``zenform launch``:
            ``"reference"`` (``agents.law.step``; default) or ``"fast"`` (its compiled
            mirror ``agents.fastlaw.law_step``: the same commands and states bit for
            bit, tests/test_controller.py). ``"fast"`` imports numba into every agent
            process (≈ 175 MB of RSS and 1.5 s of CPU each) and saves ≈ 40 µs a
            robot-step of the ≈ 0.5 ms an agent spends (docs/scaling-runtime.md).
            ``zenform sim`` is ``run.engine``'s.
        fold: Robust variant: how stage two folds the line into rows: ``"paper"`` (the
            conveyor of (17)-(23)) or ``"direct"`` (each robot of ID N goes straight to
            its slot of (2) from z_1's relayed position; default ``"direct"``;
            docs/algorithm.md, "A direct fold").
        hold: Robust variant, with keep_connected: control periods past ``ttl`` a
            neighbour gone silent is still held as a link, at the position its last
            message gave (int >= 0; 0: not held; default 150; docs/algorithm.md,
            "Holding a silent neighbour"). Both engines of ``zenform sim`` hold, bit for
            bit alike (tests/test_fastevents.py); in lockstep no robot keeps a table, and
            it does nothing.
        rejoin: Robust variant, with the direct fold: a robot of stage one without an
            ID (restarted) that hears robots of stage two takes the ID of a vacant site
            (default ``True``; docs/algorithm.md, "Holding a silent neighbour, and
            rejoining stage two").
        start_hold: Robust variant: samples a robot stands still when it starts (or
            restarts), running its law all the same, so that it has heard its neighbours,
            and they it, before it moves (int >= 0; 0: none; default 10;
            docs/algorithm.md, "The first messages, lost"). Asynchronous runs only: in
            lockstep every robot hears every neighbour at every step, and it does
            nothing.
        law: Which law runs: ``"rectangle"`` (the paper's, default) or a law of your own,
            ``"package.module:Name"`` (docs/writing-a-law.md), whose parameters are the
            ``[law]`` table. Of ``[agent]``, such a law's robots use ``variant`` (the
            paper's memoryless robot, or the robust one) and the robust robot's ``ttl``,
            ``extrapolate`` and ``dedup``; the rest are the rectangle law's.
    """

    # One set of defaults: the detector's and the readings' are the law's (LawParams),
    # the robust robot's options are its own (agents.controller.Variant).
    settle_steps: Count = _LAW["settle_steps"]
    settle_tol: PositiveFloat = _LAW["settle_tol"]
    phi_tol: PositiveFloat = _LAW["phi_tol"]
    cross_tol: InsideHalf = _LAW["cross_tol"]
    variant: Variant = "robust"
    ttl: Count = _ROBOT.ttl
    extrapolate: bool = _ROBOT.extrapolate
    dedup: bool = _ROBOT.dedup
    gain: Fraction = _ROBOT.gain
    keep_count: bool = _ROBOT.keep_count
    pose_weight: Fraction = _ROBOT.pose_weight
    anchor: Anchor = _LAW["anchor"]
    gamma: Gamma = _LAW["gamma"]
    row_change: RowChange = _LAW["row_change"]
    keep_connected: bool = _ROBOT.keep_connected
    link_margin: NonNegativeFloat = _ROBOT.link_margin
    agreement: Agreement = _ROBOT.agreement
    relay_ahead: bool = _ROBOT.relay_ahead
    engine: Engine = "reference"
    fold: Fold = _ROBOT.fold
    hold: NonNegativeInt = _ROBOT.hold
    rejoin: bool = _ROBOT.rejoin
    start_hold: NonNegativeInt = _ROBOT.start_hold
    law: str = RECTANGLE


class BurstConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[faults.burst]`` sub-table: Gilbert-Elliott burst loss (netem's parameters).

    A two-state Markov chain, stepped once per message, decides whether it is delivered.

    Attributes:
        p: Probability of moving from the good state to the bad one (in [0, 1];
            required).
        r: Probability of moving from the bad state to the good one (in [0, 1]; default
            ``1 - p``, like netem). ``p + r`` must be > 0, or the chain would never move.
        h: Probability that a message is delivered in the bad state (in [0, 1];
            default 0.0).
        k: Probability that a message is delivered in the good state (in [0, 1];
            default 1.0).
    """

    p: Probability
    r: Probability
    h: Probability = 0.0
    k: Probability = 1.0


class FaultEvent(Struct, frozen=True, forbid_unknown_fields=True):
    """One ``[[faults.events]]`` table: a scheduled fault of some robots.

    Every event must be healed by the end of the run: a pause or partition ends
    (``at + duration``), and a restart happens (``at + restart_after``), no later than
    ``run.duration``.

    Attributes:
        kind: ``"kill"`` (the robots' processes are killed), ``"pause"`` (they are
            suspended) or ``"partition"`` (they are cut off from the other robots);
            required.
        at: When the event starts, in simulated seconds (>= 0 and < ``run.duration``;
            required).
        robots: The robots it strikes: a non-empty list of distinct ids in
            ``[0, swarm.n)`` (required). A partition may not contain every robot.
        restart_after: Kill only: restart the robots' processes this many simulated
            seconds after the kill (> 0). ``None`` (absent) is a permanent crash.
        duration: Simulated seconds a pause or partition lasts (> 0; required for
            ``"pause"`` and ``"partition"``, not allowed for ``"kill"``, where it is
            ``None``).
    """

    kind: EventKind
    at: NonNegativeFloat
    robots: tuple[NonNegativeInt, ...]
    restart_after: PositiveFloat | None = None
    duration: PositiveFloat | None = None


class FaultsConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[faults]`` section: faults injected into message delivery and the robots.

    Every key must keep its default unless ``run.mode = "async"`` (``delay_dist``
    excepted).

    Attributes:
        loss: Probability that a delivery is dropped (in [0, 1]; default 0.0).
        delay: Mean delivery delay in seconds (>= 0; default 0.0).
        jitter: Delivery-delay jitter in seconds (>= 0; default 0.0).
        delay_dist: Distribution of the delay jitter: ``"uniform"``, ``"normal"`` or
            ``"pareto"`` (default ``"uniform"``).
        duplicate: Probability that a delivery is duplicated (in [0, 1]; default 0.0).
        reorder: Probability that a delivery is reordered (in [0, 1]; default 0.0).
        pose_noise: Standard deviation in metres of the noise on the pose a robot is told
            (>= 0; default 0.0).
        burst: Gilbert-Elliott burst loss, the optional ``[faults.burst]`` sub-table;
            ``None`` when absent.
        events: Scheduled robot faults, the ``[[faults.events]]`` array of tables, in file
            order (default none). Events cannot be set by ``--set`` key by key; a whole
            array of inline tables can (see :func:`apply_overrides`).
    """

    loss: Probability = 0.0
    delay: NonNegativeFloat = 0.0
    jitter: NonNegativeFloat = 0.0
    delay_dist: DelayDist = "uniform"
    duplicate: Probability = 0.0
    reorder: Probability = 0.0
    pose_noise: NonNegativeFloat = 0.0
    burst: BurstConfig | None = None
    events: tuple[FaultEvent, ...] = ()


class ClocksConfig(Struct, frozen=True, forbid_unknown_fields=True):
    """The ``[clocks]`` section: the agents' control clocks.

    Attributes:
        skew: Largest relative deviation of an agent's period from T (in [0, 1);
            default 0.0).
        jitter: Per-tick timing jitter as a fraction of T (in [0, 0.5): a sample moves
            by less than half a period, so samples stay in order; default 0.0).
        phase: ``"aligned"`` (all agents tick together) or ``"random"`` (random initial
            phases); default ``"aligned"``.

    ``skew`` and ``jitter`` must be 0 and ``phase`` ``"aligned"`` unless
    ``run.mode = "async"``.
    """

    skew: BelowOne = 0.0
    jitter: BelowHalf = 0.0
    phase: Phase = "aligned"


@dataclass(frozen=True)
class Config:
    """A complete, validated experiment configuration.

    Attributes:
        name: Name of the experiment (non-empty string; default the file's stem).
        seed: Seed of all randomness (int >= 0; default 0).
        swarm: The ``[swarm]`` section.
        params: The ``[params]`` section.
        run: The ``[run]`` section.
        agent: The ``[agent]`` section.
        faults: The ``[faults]`` section.
        clocks: The ``[clocks]`` section.
        law: The ``[law]`` section: the parameters of a law of your own (``agent.law``),
            checked against its ``Params``, as (key, value) pairs (lists as tuples, so
            that a config hashes); empty for the rectangle law.
        source: Where the config was read from (the file path). It is provenance, not
            configuration: it takes no part in ``==`` and is not written by
            :func:`config_to_dict` or :func:`config_to_toml`.
    """

    name: str
    seed: int
    swarm: SwarmConfig
    params: ParamsConfig = field(default_factory=ParamsConfig)
    run: RunConfig = field(default_factory=RunConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    clocks: ClocksConfig = field(default_factory=ClocksConfig)
    law: tuple[tuple[str, Any], ...] = ()
    source: str = field(default="<config>", compare=False)


_SECTION_TYPES: Final[dict[str, type[Struct]]] = {
    "swarm": SwarmConfig,
    "params": ParamsConfig,
    "run": RunConfig,
    "agent": AgentConfig,
    "faults": FaultsConfig,
    "clocks": ClocksConfig,
}
_SECTION_KEYS: Final[dict[str, tuple[str, ...]]] = {
    section: cls.__struct_fields__ for section, cls in _SECTION_TYPES.items()
}
_SUBTABLE_KEYS: Final[dict[str, tuple[str, ...]]] = {
    "faults.burst": BurstConfig.__struct_fields__,
}
"""The keys of each sub-table that ``--set section.table.key=...`` can reach."""
_EVENT_KEYS: Final = FaultEvent.__struct_fields__
_TOP_SCALARS: Final = ("name", "seed")
LAW_SECTION: Final = "law"  # a law of the user's own: its keys are its Params' fields
_TOP_KEYS: Final = (*_TOP_SCALARS, *_SECTION_TYPES, LAW_SECTION)


# --------------------------------------------------------------------------- validation

# A range check: its description (after "int " / "finite float ") and its predicate.
_Check = tuple[str, Callable[[float], bool]]

_GE0: Final[_Check] = (">= 0", lambda x: x >= 0)
_GE1: Final[_Check] = (">= 1", lambda x: x >= 1)
_GT0: Final[_Check] = ("> 0", lambda x: x > 0)
_HEADING: Final[_Check] = ("in [0, pi)", lambda x: 0 <= x < math.pi)


def _is_int(value: object) -> bool:
    """Return whether ``value`` is an int (a bool is not)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _as_finite_float(value: object) -> float | None:
    """Return ``value`` as a finite float, or ``None`` if it is not a finite int or float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        result = float(value)
    except OverflowError:
        return None
    return result if math.isfinite(result) else None


def _is_list(value: object) -> bool:
    """Return whether ``value`` is a TOML array (a list or a tuple)."""
    return isinstance(value, list | tuple)


def _default_name(source: str) -> str:
    """Return the default ``name`` for a config read from ``source``: the file's stem."""
    if source.startswith("<") and source.endswith(">"):
        return "config"
    return Path(source).stem or "config"


class _Table:
    """One table of a config being validated: reads its keys and reports their errors."""

    def __init__(
        self, file: str, section: str, table: Mapping[Any, Any], known: Sequence[str]
    ) -> None:
        self.file = file
        self.section = section
        self.table = table
        for key, value in table.items():
            if key not in known:
                kind = "section" if not section and isinstance(value, Mapping) else "key"
                raise ConfigError(
                    file,
                    self.key(key),
                    f"one of ({', '.join(known)})",
                    value,
                    reason=f"unknown {kind}",
                )

    def key(self, key: object) -> str:
        """Return the full dotted name of ``key``."""
        return f"{self.section}.{key}" if self.section else str(key)

    def error(self, key: str, expected: str, got: object, reason: str | None = None) -> ConfigError:
        """Return the error for a bad value of ``key``."""
        return ConfigError(self.file, self.key(key), expected, got, reason=reason)

    def raw(self, key: str) -> Any:
        """Return the value of ``key`` as given, or ``MISSING``."""
        return self.table.get(key, MISSING)

    def get_int(self, key: str, default: int | None, check: _Check) -> int:
        """Return the int ``key`` (required when ``default`` is ``None``)."""
        expected = f"int {check[0]}"
        value = self.raw(key)
        if value is MISSING:
            if default is None:
                raise self.error(key, expected, MISSING)
            return default
        if not _is_int(value) or not check[1](value):
            raise self.error(key, expected, value)
        return int(value)

    def items(
        self, key: str, length: int, expected: str, convert: Callable[[Any], Any]
    ) -> tuple[Any, ...] | None:
        """Return the list ``key`` of exactly ``length`` items, each through ``convert``.

        ``convert`` returns ``None`` for an invalid item. Returns ``None`` when the key is
        absent.
        """
        value = self.raw(key)
        if value is MISSING:
            return None
        if not _is_list(value):
            raise self.error(key, expected, value)
        if len(value) != length:
            raise self.error(key, expected, value, reason=f"{len(value)} items")
        result = []
        for i, item in enumerate(value):
            converted = convert(item)
            if converted is None:
                raise self.error(key, expected, value, reason=f"bad item [{i}] = {item!r}")
            result.append(converted)
        return tuple(result)


def _pair(check: _Check) -> Callable[[Any], tuple[float, float] | None]:
    """Return a converter of ``[a, b]`` finite floats passing ``check``, else ``None``."""

    def convert(item: Any) -> tuple[float, float] | None:
        if not _is_list(item) or len(item) != 2:
            return None
        a, b = _as_finite_float(item[0]), _as_finite_float(item[1])
        if a is None or b is None or not (check[1](a) and check[1](b)):
            return None
        return (a, b)

    return convert


_S = TypeVar("_S", bound=Struct)
_ERROR_KEY: Final = re.compile(r"at `\$\.(\w+)|required field `(\w+)`")


def _bounds(info: msgspec.inspect.IntType | msgspec.inspect.FloatType) -> str:
    """A number type's range in words: ``>= 1``, ``> 0``, ``in (0, 1]``."""
    low = (">", "(", info.gt) if info.gt is not None else (">=", "[", info.ge)
    high = ("<", ")", info.lt) if info.lt is not None else ("<=", "]", info.le)
    if high[2] is None or high[2] == FLOAT_MAX:
        return "" if low[2] is None else f" {low[0]} {low[2]:g}"
    return f" in {low[1]}{low[2]:g}, {high[2]:g}{high[1]}"


def _expects(cls: type[Struct], key: str) -> str:
    """What a value of the field ``key`` of ``cls`` is, in an error's words."""
    section = msgspec.inspect.type_info(cls)
    assert isinstance(section, msgspec.inspect.StructType)  # cls is a Struct
    (info,) = (f.type for f in section.fields if f.name == key)
    if isinstance(info, msgspec.inspect.UnionType):  # X | None: None is the key absent
        (info,) = (t for t in info.types if not isinstance(t, msgspec.inspect.NoneType))
    if isinstance(info, msgspec.inspect.BoolType):
        return "true or false"
    if isinstance(info, msgspec.inspect.IntType):
        return "int" + _bounds(info)
    if isinstance(info, msgspec.inspect.FloatType):
        return "finite float" + _bounds(info)
    if isinstance(info, msgspec.inspect.LiteralType):  # in the order declared (msgspec sorts)
        (choices,) = (get_args(t) for t in _optional(get_type_hints(cls)[key]))
        return "one of " + ", ".join(f'"{v}"' for v in choices)
    if isinstance(info, msgspec.inspect.StrType):
        return "a string"
    raise TypeError(f"no words for a config value of type {info}")


def _optional(hint: Any) -> tuple[Any, ...]:
    """The types of ``hint`` but None: itself, or the members of ``X | None``."""
    return tuple(t for t in get_args(hint) if t is not type(None)) if get_origin(hint) in (
        Union, UnionType) else (hint,)  # fmt: skip


def _decode(
    t: _Table,
    cls: type[_S],
    given: Mapping[str, Any] | None = None,
    expected: Mapping[str, str] | None = None,
) -> _S:
    """The table ``t`` as a ``cls``, each value checked against the type its field declares.

    Args:
        t: The table (its keys already checked against ``cls``'s fields).
        cls: The section's type.
        given: Values that replace the table's own (sub-tables validated apart) or fill a
            key it lacks (a default that depends on another section).
        expected: Words for a key whose valid values depend on more than its type (its
            range given by another key): they replace the type's in the error.

    Raises:
        ConfigError: naming the first key whose value is not of its field's type.
    """
    values = {**t.table, **(given or {})}
    in_order = {key: values[key] for key in cls.__struct_fields__ if key in values}
    try:  # the first bad key in the order the fields are declared
        return msgspec.convert(in_order, cls, strict=True)
    except msgspec.ValidationError as exc:
        found = _ERROR_KEY.search(str(exc))
        if found is None:  # not a key's value: a check of the whole section
            raise TypeError(f"{cls.__name__}: {exc}") from exc
        key = found.group(1) or found.group(2)
        words = (expected or {}).get(key) or _expects(cls, key)
        raise t.error(key, words, t.raw(key)) from None


def _section_table(file: str, data: Mapping[Any, Any], section: str) -> _Table:
    """Return the ``_Table`` of ``section`` (empty when absent); it must be a table."""
    table = data.get(section, {})
    if not isinstance(table, Mapping):
        raise ConfigError(file, section, f"a table [{section}]", table)
    return _Table(file, section, table, _SECTION_KEYS[section])


def _swarm(t: _Table) -> SwarmConfig:
    """Validate the ``[swarm]`` table."""
    n = t.get_int("n", None, _GE1)

    k0 = t.raw("K0")
    if k0 is MISSING:
        k0_range = (1, n)
    elif _is_list(k0) and len(k0) == 2 and all(_is_int(k) for k in k0) and 1 <= k0[0] <= k0[1] <= n:
        k0_range = (int(k0[0]), int(k0[1]))
    else:
        raise t.error("K0", f"[lo, hi] ints with 1 <= lo <= hi <= swarm.n = {n}", k0)

    k_init = t.items(
        "K_init",
        n,
        f"a list of swarm.n = {n} ints, each in 1..{n}",
        lambda k: int(k) if _is_int(k) and 1 <= k <= n else None,
    )

    area = t.raw("area")
    if area is MISSING:
        area_box = SwarmConfig(n, k0_range).area
    else:
        given = _pair(_GT0)(area)
        if given is None:
            raise t.error("area", "[width, height], two finite floats > 0", area)
        area_box = given
    if t.raw("density") is not MISSING and area is not MISSING:
        raise t.error(
            "density", "absent when swarm.area is given", t.raw("density"),
            reason="swarm.area and swarm.density both set the start's box",
        )  # fmt: skip

    positions = t.items(
        "positions",
        n,
        f"a list of swarm.n = {n} [x, y] pairs of finite floats",
        _pair(("", lambda _: True)),
    )

    def heading(value: Any) -> float | None:
        angle = _as_finite_float(value)
        return angle if angle is not None and _HEADING[1](angle) else None

    headings = t.items(
        "headings", n, f"a list of swarm.n = {n} finite floats {_HEADING[0]}", heading
    )
    lists = {"K0": k0_range, "K_init": k_init, "area": area_box, "positions": positions,
             "headings": headings}  # fmt: skip
    swarm = _decode(t, SwarmConfig, given=lists)
    if swarm.density is None:
        return swarm
    side = math.sqrt(n / swarm.density)
    return msgspec.structs.replace(swarm, area=(side, side))


def _params(t: _Table, law: str) -> ParamsConfig:
    """Validate the ``[params]`` table (``law``: ``agent.law``, whose s2 may be its own)."""
    params = _decode(t, ParamsConfig)
    s2 = default_s2(law, params.s1)
    if t.raw("s2") is MISSING and s2 is not None:
        params = msgspec.structs.replace(params, s2=s2)
    if not params.v0 < params.vmax:
        raise t.error("vmax", f"greater than params.v0 = {params.v0!r}", params.vmax)
    if not params.r > max(params.s1, params.s2):
        # The finished lattice itself would be disconnected: the law cannot hold it.
        raise t.error(
            "r", f"greater than max(params.s1, params.s2) = {max(params.s1, params.s2)!r}", params.r
        )
    return params


def _run(t: _Table, n: int) -> RunConfig:
    """Validate the ``[run]`` table of a swarm of ``n`` robots."""
    within = f"int in [1, swarm.n = {n}]"
    run = _decode(t, RunConfig, expected={"agents_per_process": within})
    if run.agents_per_process > n:
        raise t.error("agents_per_process", within, run.agents_per_process)
    return run


def _agent(t: _Table) -> AgentConfig:
    """Validate the ``[agent]`` table.

    The paper's robot reads the paper's text where it forms (``anchor``, ``gamma``); a
    pattern of the paper's other than the rectangle folds directly.
    """
    paper = {"anchor": "first", "gamma": "across"} if t.raw("variant") == "paper" else {}
    given = {k: v for k, v in paper.items() if k not in t.table}
    agent = _decode(t, AgentConfig, given=given, expected={"law": SPEC_EXPECTED})
    if not (is_lattice(agent.law) or SPEC.fullmatch(agent.law)):
        raise t.error("law", SPEC_EXPECTED, agent.law)
    if agent.law in LATTICES and agent.law != RECTANGLE and "paper" in (agent.variant, agent.fold):
        raise t.error(
            "law", 'a pattern with agent.variant = "robust" and agent.fold = "direct"',
            agent.law, reason="the triangle and the diamond fold directly, the paper's fold "
            "makes rectangles",
        )  # fmt: skip
    return agent


def _law_table(
    file: str, data: Mapping[str, Any], agent: AgentConfig
) -> tuple[tuple[str, Any], ...]:
    """The ``[law]`` table, checked against the parameters of the law ``agent.law`` names."""
    table = data.get("law", {})
    if not isinstance(table, Mapping):
        raise ConfigError(file, "law", "a table [law]", table)
    if is_lattice(agent.law):
        for key, value in table.items():
            raise ConfigError(
                file, f"law.{key}", "no [law] table with agent.law = \"rectangle\"", value,
                reason="the rectangle law's parameters are [params] and [agent]",
            )  # fmt: skip
        return ()
    values = check_values(load_law(agent.law, file), table, file)
    return tuple((key, _frozen(value)) for key, value in values.items())


def _frozen(value: Any) -> Any:
    """``value`` with every list a tuple (a config hashes)."""
    return tuple(_frozen(v) for v in value) if isinstance(value, list | tuple) else value


def _burst(t: _Table) -> BurstConfig | None:
    """Validate the optional ``[faults.burst]`` sub-table of the ``[faults]`` table ``t``."""
    table = t.raw("burst")
    if table is MISSING:
        return None
    if not isinstance(table, Mapping):
        raise t.error("burst", "a table [faults.burst]", table)
    b = _Table(t.file, t.key("burst"), table, _SUBTABLE_KEYS["faults.burst"])
    p = _as_finite_float(b.raw("p"))
    netem = {"r": 1.0 - p} if p is not None and b.raw("r") is MISSING else {}  # netem's default
    burst = _decode(b, BurstConfig, given=netem)
    if not burst.p + burst.r > 0:
        raise b.error(
            "r",
            f"finite float in (0, 1] since {b.key('p')} = {burst.p!r}",
            b.raw("r"),
            reason="p + r must be > 0 (the chain would never move)",
        )
    return burst


def _event(t: _Table, n: int, duration: float) -> FaultEvent:
    """Validate one ``[[faults.events]]`` table ``t`` of a swarm of ``n`` robots.

    ``duration`` is ``run.duration``, by which every event must be healed.
    """
    expected = f"a non-empty list of distinct robot ids, ints in [0, swarm.n = {n})"
    robots = t.raw("robots")
    if robots is MISSING or not _is_list(robots) or not robots:
        raise t.error("robots", expected, robots)
    seen: set[int] = set()
    for i, robot in enumerate(robots):
        if not _is_int(robot) or not 0 <= robot < n:
            raise t.error("robots", expected, robots, reason=f"bad item [{i}] = {robot!r}")
        if robot in seen:
            raise t.error("robots", expected, robots, reason=f"robot {robot} is listed twice")
        seen.add(int(robot))

    kind = t.raw("kind")  # what a kind of event may not have, whatever its value
    if kind == "kill" and t.raw("duration") is not MISSING:
        raise t.error(
            "duration",
            "no duration for a kill (restart_after restarts the robots)",
            t.raw("duration"),
            reason='not allowed for kind = "kill"',
        )
    if kind in ("pause", "partition") and t.raw("restart_after") is not MISSING:
        raise t.error(
            "restart_after",
            'no restart_after (it is for kind = "kill")',
            t.raw("restart_after"),
            reason=f'not allowed for kind = "{kind}"',
        )
    within = f"finite float in [0, run.duration = {duration!r})"
    event = _decode(t, FaultEvent, given={"robots": tuple(robots)}, expected={"at": within})
    if not event.at < duration:
        raise t.error("at", within, t.raw("at"))
    if event.kind == "partition" and len(seen) == n:
        raise t.error(
            "robots",
            f"fewer than swarm.n = {n} robots",
            robots,
            reason="a partition of every robot cuts nobody off",
        )
    if event.kind == "kill":
        if event.restart_after is not None and not event.at + event.restart_after <= duration:
            raise t.error(
                "restart_after",
                f"at + restart_after <= run.duration = {duration!r}",
                event.restart_after,
                reason="the robots would not be restarted by the end of the run",
            )
        return event

    if event.duration is None:
        raise t.error("duration", "finite float > 0", MISSING)
    if not event.at + event.duration <= duration:
        raise t.error(
            "duration",
            f"at + duration <= run.duration = {duration!r}",
            event.duration,
            reason=f"the {event.kind} would not end by the end of the run",
        )
    return event


def _events(t: _Table, n: int, duration: float) -> tuple[FaultEvent, ...]:
    """Validate the ``[[faults.events]]`` array of tables of the ``[faults]`` table ``t``."""
    events = t.raw("events")
    if events is MISSING:
        return ()
    expected = "an array of tables [[faults.events]]"
    if not _is_list(events):
        raise t.error("events", expected, events)
    result = []
    for i, event in enumerate(events):
        if not isinstance(event, Mapping):
            raise t.error("events", expected, events, reason=f"bad item [{i}] = {event!r}")
        table = _Table(t.file, f"{t.key('events')}[{i}]", event, _EVENT_KEYS)
        result.append(_event(table, n, duration))
    return tuple(result)


def _faults(t: _Table, n: int, duration: float) -> FaultsConfig:
    """Validate the ``[faults]`` table of a swarm of ``n`` robots run for ``duration`` s."""
    return _decode(t, FaultsConfig, given={"burst": _burst(t), "events": _events(t, n, duration)})


def _clocks(t: _Table) -> ClocksConfig:
    """Validate the ``[clocks]`` table."""
    return _decode(t, ClocksConfig)


_ASYNC_ONLY: Final = (
    *(("faults", key) for key in ("loss", "delay", "jitter", "duplicate", "reorder")),
    *(("faults", key) for key in ("pose_noise", "burst", "events")),
    *(("clocks", key) for key in ("skew", "jitter", "phase")),
)
"""The keys that must keep their default under ``run.mode = "lockstep"``, in check order."""


def _check_lockstep(run: RunConfig, sections: Mapping[str, tuple[_Table, Any]]) -> None:
    """Raise if a lockstep ``run`` sets a fault or clock key (see ``_ASYNC_ONLY``).

    ``sections`` maps ``"faults"`` and ``"clocks"`` to their table and validated section.
    """
    if run.mode != "lockstep":
        return
    for section, key in _ASYNC_ONLY:
        table, value = sections[section]
        default = getattr(_SECTION_TYPES[section](), key)
        if getattr(value, key) != default:
            raise table.error(
                key,
                f'its default, {_describe(default)} (faults and clocks need run.mode = "async")',
                table.raw(key),
                reason='not allowed with run.mode = "lockstep"',
            )


def _check_shared_processes(k: int, n: int, t: _Table, events: Sequence[FaultEvent]) -> None:
    """Raise if two kill/pause events strike one process of ``k`` of ``n`` robots at once.

    A process goes down and comes back as a whole, so two different outages of it
    that overlap in time cannot both be carried out (``t`` is the ``[faults]`` table).
    """
    if k == 1:
        return
    seen: list[tuple[int, frozenset[int], tuple[str, float, float]]] = []
    for j, event in enumerate(events):
        if event.kind == "partition":
            continue
        span = event.restart_after if event.kind == "kill" else event.duration
        outage = (event.kind, event.at, event.at + span if span is not None else math.inf)
        processes = frozenset(robot // k for robot in event.robots)
        for i, others, other in seen:
            shared = processes & others
            overlap = outage[1] < other[2] and other[1] < outage[2]
            if shared and overlap and outage != other:
                p = min(shared)
                robots = f"{p * k}-{min(p * k + k, n) - 1}"
                raise ConfigError(
                    t.file,
                    f"{t.key('events')}[{j}].robots",
                    f"robots whose process is not down then (run.agents_per_process = {k} "
                    f"puts robots {robots} in one process, struck by {t.key('events')}[{i}])",
                    list(event.robots),
                    reason="overlapping outages of one process",
                )
        seen.append((j, processes, outage))


def toml_value(value: Any) -> str:
    """Return ``value`` as a TOML value that reads back with the same type and value.

    Args:
        value: A str, int, float, bool, or a list or table of them.

    Returns:
        The TOML text (the VALUE of a ``KEY=VALUE`` override).

    Raises:
        TypeError: ``value`` is of another type (a TOML date, for example).
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return int.__repr__(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return float.__repr__(value)
    if isinstance(value, str):
        # JSON's escapes are TOML's; DEL is the one control character JSON leaves bare.
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        pairs = ", ".join(f"{toml_value(str(k))} = {toml_value(v)}" for k, v in value.items())
        return "{" + pairs + "}"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as a config value")


def _describe(default: Any) -> str:
    """Return a default value in words for an error message."""
    if default is None:
        return "absent"
    if default == ():
        return "no events"
    return toml_value(default)


def config_from_dict(data: Mapping[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed config (as :func:`tomllib.loads` returns it) and fill in defaults.

    Lists may be given as lists or tuples; they are stored as tuples.

    Args:
        data: The config's top-level table.
        source: Name of where ``data`` came from (normally the file path); it is the
            ``file`` of any error, ``Config.source``, and its stem is the default
            ``name`` (``"config"`` for a pseudo-name like ``"<config>"``).

    Returns:
        The validated, fully resolved config.

    Raises:
        ConfigError: On an unknown key or section, a section that is not a table, a
            missing required key (``swarm.n``, ``faults.burst.p``, or ``kind``, ``at``,
            ``robots`` or ``duration`` of an event), a value of the wrong type or out of
            range, or a fault or clock key away from its default in a lockstep run.
            Errors inside an event name ``faults.events[i].KEY`` (``i`` from 0).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(source, "<root>", "a table", data)
    top = _Table(source, "", data, _TOP_KEYS)

    name = top.raw("name")
    if name is MISSING:
        name = _default_name(source)
    elif not isinstance(name, str) or not name:
        raise top.error("name", "a non-empty string", name)
    seed = top.get_int("seed", 0, _GE0)

    swarm = _swarm(_section_table(source, data, "swarm"))
    agent = _agent(_section_table(source, data, "agent"))
    params = _params(_section_table(source, data, "params"), agent.law)
    run_table = _section_table(source, data, "run")
    run = _run(run_table, swarm.n)
    faults_table = _section_table(source, data, "faults")
    faults = _faults(faults_table, swarm.n, run.duration)
    clocks_table = _section_table(source, data, "clocks")
    clocks = _clocks(clocks_table)
    _check_lockstep(run, {"faults": (faults_table, faults), "clocks": (clocks_table, clocks)})
    _check_shared_processes(run.agents_per_process, swarm.n, faults_table, faults.events)
    law = _law_table(source, data, agent)
    return Config(
        name=name,
        seed=seed,
        swarm=swarm,
        params=params,
        run=run,
        agent=agent,
        faults=faults,
        clocks=clocks,
        law=law,
        source=source,
    )


# --------------------------------------------------------------------------- overrides


def parse_override(text: str) -> tuple[str, Any]:
    """Parse one ``--set`` override, ``KEY=VALUE``.

    KEY is a top-level key (``seed``), ``section.key`` (``swarm.K0``) or
    ``section.table.key`` (``faults.burst.p``); surrounding whitespace is stripped.
    VALUE is parsed as a TOML value (``3``, ``[4, 4]``, ``false``, ``"random"``,
    ``{p = 0.1}``, ``[{kind = "kill", at = 5, robots = [0]}]``); if it is not one, it is
    taken as a bare string (with surrounding whitespace stripped), so
    ``clocks.phase=random`` works after the shell has removed the quotes. Whether KEY
    exists is checked by :func:`apply_overrides`.

    Args:
        text: The override as given on the command line.

    Returns:
        ``(key, value)``.

    Raises:
        ConfigError: If ``text`` has no ``=`` or an empty KEY (``file`` is ``--set``,
            ``key`` is ``<override>``).
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(
            OVERRIDE_FILE,
            "<override>",
            "KEY=VALUE with KEY a top-level key (seed) or section.key (swarm.n)",
            text,
            reason="malformed override",
        )
    try:
        document = tomllib.loads("v = " + raw)
    except tomllib.TOMLDecodeError:
        return key, raw.strip()
    if list(document) != ["v"]:  # e.g. VALUE smuggled a line break and more keys in
        return key, raw.strip()
    return key, document["v"]


def _thaw(value: Any) -> Any:
    """Return a deep copy of ``value`` with every mapping turned into a plain dict."""
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_thaw(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_thaw(v) for v in value)
    return value


def _unknown_override(key: str, value: Any) -> ConfigError:
    """Return the error for an override of a key that does not exist."""
    section, _, sub = key.partition(".")
    table, dot, _ = key.rpartition(".")
    if dot and table in _SUBTABLE_KEYS:
        return ConfigError(
            OVERRIDE_FILE,
            key,
            f"a key of [{table}]: one of ({', '.join(_SUBTABLE_KEYS[table])})",
            value,
            reason="unknown key",
        )
    if section in _SECTION_KEYS:
        keys = ", ".join(_SECTION_KEYS[section])
        if not sub:
            return ConfigError(
                OVERRIDE_FILE,
                key,
                f"{section}.KEY with KEY one of ({keys})",
                value,
                reason="a whole section cannot be set",
            )
        return ConfigError(
            OVERRIDE_FILE,
            key,
            f"a key of [{section}]: one of ({keys})",
            value,
            reason="unknown key",
        )
    return ConfigError(
        OVERRIDE_FILE,
        key,
        f"one of ({', '.join(_TOP_SCALARS)}) or section.key with section one of "
        f"({', '.join(_SECTION_KEYS)})",
        value,
        reason="unknown key",
    )


def apply_overrides(
    data: Mapping[str, Any], overrides: Sequence[str], source: str = "<config>"
) -> dict[str, Any]:
    """Apply ``--set KEY=VALUE`` overrides to a parsed config, before validation.

    Overrides are applied in order (a later one wins). Values are not validated here;
    :func:`config_from_dict` does that, and its errors name the config file.

    A key of a sub-table is set with a three-part KEY (``faults.burst.p=0.1``), which
    creates the sub-table if it is absent; a whole sub-table can be set as an inline
    table (``faults.burst={p = 0.1, r = 0.5}``). Fault events are not set one key at a
    time: ``faults.events=[{...}, ...]`` replaces the whole array with the given inline
    tables (``faults.events=[]`` removes every event).

    Args:
        data: The parsed config; it is not modified.
        overrides: The ``KEY=VALUE`` texts (see :func:`parse_override`).
        source: Name of the config file, for the error raised when an override targets a
            section that ``data`` has as a non-table.

    Returns:
        A new dict: a deep copy of ``data`` with the overrides applied.

    Raises:
        ConfigError: If an override is malformed or names an unknown key (``file`` is
            ``--set``), or if its section or sub-table in ``data`` is not a table
            (``file`` is ``source``).
    """
    result: dict[str, Any] = _thaw(data)
    for text in overrides:
        key, value = parse_override(text)
        section, dot, sub = key.partition(".")
        if not dot:
            if key not in _TOP_SCALARS:
                raise _unknown_override(key, value)
            result[key] = value
            continue
        path = [section]
        subtable, dot, leaf = sub.partition(".")
        if dot:
            if leaf not in _SUBTABLE_KEYS.get(f"{section}.{subtable}", ()):
                raise _unknown_override(key, value)
            path.append(subtable)
        elif section == LAW_SECTION and sub:
            leaf = sub  # the law's own keys: checked against its Params on validation
        elif section not in _SECTION_KEYS or sub not in _SECTION_KEYS[section]:
            raise _unknown_override(key, value)
        else:
            leaf = sub
        table = result
        for depth in range(len(path)):
            table = table.setdefault(path[depth], {})
            if not isinstance(table, dict):
                name = ".".join(path[: depth + 1])
                raise ConfigError(source, name, f"a table [{name}]", table)
        table[leaf] = value
    return result


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read, override and validate a TOML config file.

    Args:
        path: The config file.
        overrides: ``--set`` overrides, ``KEY=VALUE`` (see :func:`parse_override`),
            applied before validation.

    Returns:
        The validated, fully resolved config; its ``source`` is ``str(path)``.

    Raises:
        ConfigError: If the file cannot be read or is not valid TOML (``key`` is
            ``<file>``, ``got`` the underlying exception), if an override is malformed
            or unknown (``file`` is ``--set``), or if the result is not a valid config
            (``file`` is ``str(path)``).
    """
    file = str(path)
    try:
        with open(path, "rb") as stream:
            data = tomllib.load(stream)
    except OSError as exc:
        raise ConfigError(file, "<file>", "a readable TOML file", exc) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "<file>", "valid TOML", exc) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "<file>", "UTF-8 encoded TOML", exc) from exc
    return config_from_dict(apply_overrides(data, overrides, file), source=file)


# --------------------------------------------------------------------------- output


def _plain(value: Any) -> Any:
    """Return ``value`` as plain data, recursively.

    Tuples become lists and sections dicts of their fields that are not ``None``.
    """
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Struct):
        return {key: _plain(v) for key, v in msgspec.structs.asdict(value).items() if v is not None}
    return value


def config_to_dict(config: Config) -> dict[str, Any]:
    """Return the fully resolved config as plain data (the shape of a parsed TOML file).

    Every key is present with its resolved value (defaults included), lists are lists,
    and optional keys that are absent (``None``) are omitted. ``faults.burst`` is a
    nested dict (omitted when ``None``) and ``faults.events`` a list of dicts (``[]``
    when there are none), each without its ``None`` fields. ``source`` is not included.
    :func:`config_from_dict` turns the result back into an equal :class:`Config`.

    Args:
        config: The config.

    Returns:
        ``{"name": ..., "seed": ..., "swarm": {...}, "params": {...}, ...}``.
    """
    result: dict[str, Any] = {"name": config.name, "seed": config.seed}
    for section in _SECTION_TYPES:
        result[section] = _plain(getattr(config, section))
    if config.swarm.density is not None:  # the area follows from it
        del result["swarm"]["area"]
    if config.law:
        result[LAW_SECTION] = {key: _plain(value) for key, value in config.law}
    return result


def config_to_toml(config: Config) -> str:
    """Return the fully resolved config as TOML text (tomli-w's).

    Every key is written explicitly (defaults included; absent optional keys omitted),
    floats with their shortest round-tripping repr, so :func:`load_config` reads the
    text back to a :class:`Config` equal to ``config``, whatever the file is called.
    A section's sub-tables follow its plain keys: ``[faults.burst]``, then one
    ``[[faults.events]]`` table per event (``events = []`` when there are none).

    Args:
        config: The config.

    Returns:
        The TOML document.
    """
    return "# zenform config, fully resolved\n" + tomli_w.dumps(config_to_dict(config))
