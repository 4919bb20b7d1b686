"""`zenform sim`: run a config in process, synchronously or in virtual time.

Builds the law's parameters and the initial conditions from a config, steps the
synchronous Simulator (`run.mode = "lockstep"`) or the event simulator (`"async"`:
clocks, faults, nemesis), evaluates Definition 2.1 every `run.metric_period`, streams
the log, and returns the summary of the run-directory contract.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from zenform.agents.law import LawParams
from zenform.agents.lawload import params_of
from zenform.agents.state import STAGE_RECTANGLE, Broadcast
from zenform.experiments.errors import ConfigError
from zenform.experiments.progress import Progress
from zenform.experiments.run import rundir
from zenform.experiments.run.config import Config
from zenform.experiments.run.laws import LATTICES, is_lattice, load_law
from zenform.experiments.run.plots import plot_trajectories
from zenform.experiments.run.scenario import channel_of, clocks_of, outages_of, variant_of
from zenform.world.errors import InitialConditionError
from zenform.world.eventsim import EventSettings, EventSimulator
from zenform.world.fastevents import FastEventSimulator
from zenform.world.fastsim import FastSimulator
from zenform.world.formation import FORMED_TOLERANCE, fit_lattice, is_formed_strict
from zenform.world.initial import InitialConditions, draw_initial
from zenform.world.laws import LawRobots, RectangleRobots, Robots
from zenform.world.phases import phase_durations
from zenform.world.runlog import FULL_LOG, LOG_NAME, LogEstimate, LogPolicy, LogWriter, pose_record
from zenform.world.sim import LawSimulator, Lockstep, Simulator, SwarmSnapshot
from zenform.world.spatial import neighbourhoods
from zenform.world.tracking import RunTracker, Scored, Tracker, consensus_K

# stop_when_formed stops once the run is formed, its error is below this fraction of
# min(s1, s2), and every robot is in stage two (with K̄ = 1 and s1 = s2 the stage-one line
# already is a lattice: the run goes on to show the algorithm fold it).
FINAL_TOLERANCE = 0.01
MAX_TRAJECTORY_FLOATS = 4_000_000  # positions kept in memory for the plot
BYTES_PER_MB = 1_000_000


def law_params(config: Config) -> LawParams:
    """The law's parameters from a config, as its variant runs them.

    The agent's tolerances are fractions of s1.
    """
    p, a = config.params, config.agent
    law = LawParams(
        n=config.swarm.n,
        s1=p.s1,
        s2=p.s2,
        T=p.T,
        v0=p.v0,
        vmax=p.vmax,
        settle_steps=a.settle_steps,
        settle_tol=a.settle_tol * p.s1,
        phi_tol=a.phi_tol,
        cross_tol=a.cross_tol * p.s1,
        anchor=a.anchor,
        gamma=a.gamma,
        row_change=a.row_change,
        r=p.r,
        shift=LATTICES[a.law],
    )
    return variant_of(config).law(law)


def initial_conditions(config: Config) -> InitialConditions:
    """The initial conditions of a config; a start that cannot be had is a ConfigError."""
    s = config.swarm
    try:
        return draw_initial(
            s.n,
            config.params.r,
            config.seed,
            K_range=s.K0,
            area=s.area,
            K_init=s.K_init,
            positions=s.positions,
            headings=s.headings,
        )
    except InitialConditionError as exc:
        key = "swarm.positions" if s.positions is not None else "swarm.area"
        raise ConfigError(
            config.source, key, "a start whose r-disk graph is connected", str(exc)
        ) from exc


def lattice_degree(n: int, s1: float, s2: float, r: float) -> float:
    """Mean neighbours within r of the robots on the squarest lattice of n sites."""
    K = max(1, round(math.sqrt(n * s2 / s1)))
    i = np.arange(n)
    sites = np.column_stack(((i % K) * s1, (i // K) * s2)).astype(float)
    return neighbourhoods(sites, r).links / n


def log_estimate(config: Config, ic: InitialConditions) -> LogEstimate:
    """The estimated size of the full log of `config`'s run of `run.duration` s.

    The receivers of one broadcast are taken as the larger of the start's mean degree
    and that of a square lattice of n robots (the swarm gathers into one), with the
    duplicated copies on top: an upper estimate for most runs.
    """
    p, n = config.params, ic.n
    start_degree = neighbourhoods(ic.positions, p.r).links / n
    degree = min(n - 1, max(start_degree, lattice_degree(n, p.s1, p.s2, p.r)))
    return LogEstimate.of(
        n,
        max(1, math.ceil(config.run.duration / p.T - 1e-9)),
        degree * (1.0 + config.faults.duplicate),
        timing=config.run.mode == "async",
    )


def log_policy(config: Config, ic: InitialConditions) -> LogPolicy:
    """Which periodic records the run log of `config` keeps (`run.log` and its keys)."""
    run = config.run
    auto = FULL_LOG
    if run.log == "budget":
        auto = LogPolicy.within(run.log_budget * BYTES_PER_MB, log_estimate(config, ic))
    return LogPolicy(
        state_every=run.log_every or auto.state_every,
        decisions_every=run.decisions_every or auto.decisions_every,
    )


def run_sim(config: Config, out: Path | None, progress: Progress | None = None) -> dict[str, Any]:
    """Run `config` in process: the synchronous simulator, or the event simulator.

    `run.mode = "lockstep"` runs the paper's synchronous system (world.sim);
    `run.mode = "async"` runs the robots' own clocks, the faulty channel and the
    nemesis schedule in virtual time (world.eventsim), as `zenform launch` runs them
    for real.

    Args:
        config: a validated config.
        out: the run directory to write, or None to write nothing (sweeps).
        progress: where to show progress, or None.

    Returns:
        The summary (the dict written to summary.json).

    Raises:
        ConfigError: the config has no connected start.
    """
    ic = initial_conditions(config)
    rectangle = is_lattice(config.agent.law)
    T = config.params.T
    steps = max(1, math.ceil(config.run.duration / T - 1e-9))
    stride = max(1, steps * ic.n * 2 // MAX_TRAJECTORY_FLOATS)
    robots = None if rectangle else law_robots(config)
    log = None
    if out is not None:
        out = rundir.prepare(out, config)
        policy = log_policy(config, ic)
        log = LogWriter(out / LOG_NAME, policy)
        head = {
            "kind": "run",
            "schema": 1,
            "n": ic.n,
            "mode": "sim",
            "timing": config.run.mode,
            "variant": config.agent.variant,
            "seed": config.seed,
            "name": config.name,
            "params": params_dict(config),
        }
        if robots is not None:
            head["law"] = config.agent.law
        if not policy.full:  # a full log's run record is what it always was
            head["log"] = policy.as_record()
        log.write(head)
    outcome: _Outcome
    try:
        if robots is not None:
            outcome = _run_law(config, ic, robots, steps, stride, log, progress)
        elif config.run.mode == "async":
            outcome = _run_events(config, ic, law_params(config), stride, log, progress)
        else:
            outcome = _run_lockstep(config, ic, law_params(config), steps, stride, log, progress)
    except BaseException:
        if log is not None:
            log.close()  # keep every step written so far
        raise
    k, t, positions, shared, tracker, reason = outcome
    tracker.trajectory.append(positions.copy())
    summary = summarise(config, "sim", k, t, positions, shared, tracker, reason)
    if isinstance(tracker, RunTracker):
        rows = "-".join(str(r) for r in summary["rows"])
        title = (
            f"{config.name}: n = {ic.n}, K̄ = {summary['K']}, rows {rows}, "
            f"{'formed' if summary['formed'] else 'not formed'}, t = {t:.1f} s"
        )
        fit = tracker.fit
        sites = fit.sites if summary["formed"] and fit is not None else None
    else:
        title = (
            f"{config.name}: n = {ic.n}, law {summary['law']}, "
            f"{'formed' if summary['formed'] else 'not formed'}, t = {t:.1f} s"
        )
        sites = None
    if log is not None:
        log.write(pose_record(k, t, positions), always=True)
        log.write({"kind": "end", "steps": k, "final_time": t, "reason": reason})
        log.close()
    if out is not None:
        rundir.write_summary(out, summary)
        plot_trajectories(
            np.stack(tracker.trajectory), out / rundir.TRAJECTORIES_NAME, title, sites=sites
        )
    if reason == "interrupted":
        raise KeyboardInterrupt
    return summary


def law_robots(config: Config) -> LawRobots:
    """The law of the user's own that `config` names, its parameters and its robots."""
    law = load_law(config.agent.law, config.source)
    p = config.params
    params = params_of(law, dict(config.law), config.swarm.n, p.T, p.vmax, p.r)
    variant = variant_of(config)
    return LawRobots(law, params, p.T, p.vmax, p.r, variant, config.agent.law, config.law)


def _run_law(
    config: Config,
    ic: InitialConditions,
    robots: LawRobots,
    steps: int,
    stride: int,
    log: LogWriter | None,
    progress: Progress | None,
) -> _Outcome:
    """A law of the user's own, on the reference engines: lockstep, or in virtual time."""
    if config.run.mode == "async":
        settings = event_settings(config, ic, robots, stride, final_tolerance=0.0)
        simulator = EventSimulator(settings, channel_of(config), log)

        def show(t: float, fit: Scored, shared: list[Any], formed: bool) -> None:
            if progress is not None:
                progress.update(_status(t, fit.error, None, formed))

        run = simulator.run(show)
        if progress is not None:
            progress.update(_status(run.t, run.tracker.error, None, run.tracker.formed), force=True)
            progress.close()
        return run.steps, run.t, run.positions, run.shared, run.tracker, run.reason
    starts = [robots.start(i, ic) for i in range(ic.n)]
    sim = LawSimulator(robots.law, robots.params, config.params.r, robots.T, robots.vmax,
                       starts, ic.positions)  # fmt: skip
    tracker = robots.tracker(log, stride)

    def step() -> None:
        sim.advance(lambda snap: tracker.observe(snap.k, snap.t, snap.positions, snap.shared,
                                                 snap.links))  # fmt: skip

    def measure() -> _Measured:
        shared = sim.shared()
        tracker.measure(sim.k, sim.t, sim.positions, shared)
        return tracker.error, None, tracker.finished(sim.t, 0.0, shared)

    reason = _step_until(config, sim, robots.T, steps, step, measure, tracker, log, progress)
    return sim.k, sim.t, sim.positions, sim.shared(), tracker, reason


_Measured = tuple[float, list[int] | None, bool]  # error (m), stages (or None), finished


def _step_until(
    config: Config,
    sim: Lockstep | FastSimulator,
    T: float,
    steps: int,
    step: Callable[[], None],
    measure: Callable[[], _Measured],
    tracker: Tracker,
    log: LogWriter | None,
    progress: Progress | None,
) -> str:
    """Step a lockstep run to its end; why it ended.

    `step` advances one step (observed, of T s), `measure` evaluates the metric now: every
    `run.metric_period`, at the last step, and once at the end if it was not.
    """
    metric_every = max(1, round(config.run.metric_period / T))
    reason = "duration"
    last: _Measured | None = None
    try:
        while sim.k < steps:
            step()
            if sim.k % metric_every == 0 or sim.k == steps:
                last = error, stages, finished = measure()
                if progress is not None:
                    progress.update(_status(sim.t, error, stages, tracker.formed))
                if config.run.stop_when_formed and finished:
                    reason = "formed"
                    break
            if log is not None:
                log.flush()
    except KeyboardInterrupt:
        reason = "interrupted"
    if last is None or tracker.measured_at != sim.k:
        last = measure()
    if progress is not None:
        progress.update(_status(sim.t, last[0], last[1], tracker.formed), force=True)
        progress.close()
    return reason


_Outcome = tuple[int, float, np.ndarray, list[Any], Tracker, str]


def _run_lockstep(
    config: Config,
    ic: InitialConditions,
    params: LawParams,
    steps: int,
    stride: int,
    log: LogWriter | None,
    progress: Progress | None,
) -> _Outcome:
    """The paper's synchronous system, step by step, on the engine the config names."""
    fast = config.run.engine == "fast"
    engine = FastSimulator if fast else Simulator
    sim: Simulator | FastSimulator = engine(params, config.params.r, ic)
    tol_final = FINAL_TOLERANCE * min(params.s1, params.s2)
    tracker = RunTracker(log, stride, s1=params.s1, s2=params.s2, shift=params.shift)

    def observe(snap: SwarmSnapshot) -> None:
        tracker.observe(snap.k, snap.t, snap.positions, snap.shared, snap.links)

    def step() -> None:
        if isinstance(sim, FastSimulator):
            sim.advance(tracker)
        else:
            sim.advance(observe)

    def measure() -> _Measured:  # from K and the stages: the fast engine's rows, unpacked
        fit = tracker.measure_K(sim.k, sim.t, sim.positions, sim.Ks())
        stages = sim.stages()
        everyone = all(s == STAGE_RECTANGLE for s in stages)
        return fit.error, stages, tracker.finished_stages(sim.t, tol_final, everyone)

    reason = _step_until(config, sim, params.T, steps, step, measure, tracker, log, progress)
    return sim.k, sim.t, sim.positions, sim.shared(), tracker, reason


def _run_events(
    config: Config,
    ic: InitialConditions,
    params: LawParams,
    stride: int,
    log: LogWriter | None,
    progress: Progress | None,
) -> _Outcome:
    """The robots' own clocks, the channel and the nemesis schedule, in virtual time."""
    settings = event_settings(config, ic, params, stride)
    engine = FastEventSimulator if config.run.engine == "fast" else EventSimulator
    simulator = engine(settings, channel_of(config), log)

    def show(t: float, fit: Scored, shared: list[Any], formed: bool) -> None:
        if progress is not None:
            progress.update(_status(t, fit.error, [s.stage for s in shared], formed))

    result = simulator.run(show)
    if progress is not None:
        tracker, stages = result.tracker, [s.stage for s in result.shared]
        progress.update(_status(result.t, tracker.error, stages, tracker.formed), force=True)
        progress.close()
    return result.steps, result.t, result.positions, result.shared, result.tracker, result.reason


def event_settings(
    config: Config,
    ic: InitialConditions,
    law: LawParams | Robots,
    stride: int,
    final_tolerance: float | None = None,
) -> EventSettings:
    """What the event simulator runs for `config` (either engine; rectangle: its params).

    `final_tolerance` (m) is what `run.stop_when_formed` stops within; by default the
    rectangle's, a share of min(s1, s2).
    """
    if isinstance(law, LawParams):
        robots: Robots = RectangleRobots(law, variant_of(config))
        tolerance = FINAL_TOLERANCE * min(law.s1, law.s2)
    else:
        robots, tolerance = law, 0.0
    return EventSettings(
        robots=robots,
        r=config.params.r,
        initial=ic,
        clocks=clocks_of(config),
        duration=config.run.duration,
        metric_period=config.run.metric_period,
        stop_when_formed=config.run.stop_when_formed,
        final_tolerance=tolerance if final_tolerance is None else final_tolerance,
        outages=outages_of(config),
        stride=stride,
    )


def params_dict(config: Config) -> dict[str, float]:
    """The `params` of summary.json and of the log's run record."""
    p = config.params
    return {"s1": p.s1, "s2": p.s2, "r": p.r, "T": p.T, "v0": p.v0, "vmax": p.vmax}


def _status(t: float, error: float, stages: list[int] | None, formed: bool) -> str:
    """The progress line: time, (the rectangle's stages,) the error, formed."""
    count = collections.Counter(stages or ())
    stage = f"  stage 1: {count.get(1, 0):3d}  stage 2: {count.get(2, 0):3d}" if stages else ""
    return f"t = {t:8.1f} s{stage}  error {error:9.4f} m  {'formed' if formed else ''}"


def formed_strict(
    config: Config, positions: np.ndarray, shared: list[Broadcast], tracker: RunTracker
) -> bool:
    """Definition 2.1 read literally at the end: (2) as printed, phi-bar in [0, pi).

    `formed` accepts mirror images of (2) and any phi-bar: the law stacks rows along
    -l(phi-bar) as (17) and the text say, (2) along +l(phi-bar) (docs/algorithm.md).
    """
    agreed = consensus_K(shared)
    if not tracker.formed or agreed is None:
        return False
    p = config.params
    fit = fit_lattice(positions, p.s1, p.s2, agreed, strict=True, shift=LATTICES[config.agent.law])
    return is_formed_strict(fit, p.s1, p.s2, agreed)


def run_summary(
    config: Config,
    mode: str,
    steps: int,
    t: float,
    positions: np.ndarray,
    tracker: Tracker,
    reason: str,
    rejected: dict[str, int] | None = None,
) -> dict[str, Any]:
    """What summary.json says of a finished run of any law (the run-directory contract)."""
    velocity = tracker.velocity()
    return {
        "name": config.name,
        "n": config.swarm.n,
        "mode": mode,
        "timing": config.run.mode,
        "law": config.agent.law,
        "variant": config.agent.variant,
        "engine": config.run.engine if mode == "sim" else config.agent.engine,
        "seed": config.seed,
        "formed": tracker.formed,
        "formation_error": tracker.error,
        "time_to_form": tracker.time_to_form,
        "steps": steps,
        "final_time": t,
        "stop_reason": reason,
        "final_positions": positions.tolist(),
        "formation_velocity": velocity,
        "formation_speed": float(np.hypot(velocity[0], velocity[1])),
        "connected": tracker.disconnected_at is None,
        "disconnected_at": tracker.disconnected_at,
        "messages": {
            "sent": tracker.sent,
            "delivered": tracker.delivered,
            "dropped": tracker.dropped,
            "rejected": dict(rejected or {}),  # by reason
            "rejected_total": sum((rejected or {}).values()),
        },
        "params": params_dict(config),
    }


def summarise(
    config: Config,
    mode: str,
    steps: int,
    t: float,
    positions: np.ndarray,
    shared: list[Any],
    tracker: Tracker,
    reason: str,
    rejected: dict[str, int] | None = None,
) -> dict[str, Any]:
    """The summary.json of a finished run: `run_summary`, and what its law adds.

    The rectangle law (and its patterns) add Definition 2.1's fit, K̄, the rows and the
    stages' moments; a law of the user's own its parameters (and the reference engine,
    the compiled ones being the rectangle's).
    """
    summary = run_summary(config, mode, steps, t, positions, tracker, reason, rejected)
    if not isinstance(tracker, RunTracker):
        return {**summary, "engine": "reference", "law_params": dict(config.law)}
    fit = tracker.fit
    if fit is None:
        raise ValueError("summarise needs at least one measurement")
    clock = tracker.phases
    milestones = {
        "agreed_at": clock.agreed_at,
        "aligned_at": clock.aligned_at,
        "counted_at": clock.counted_at,
    }
    return {
        **summary,
        "K": consensus_K(shared),
        "formed_strict": formed_strict(config, positions, shared, tracker),
        "formation_error": fit.error,
        "formed_tolerance": FORMED_TOLERANCE * min(config.params.s1, config.params.s2),
        "rows": list(fit.rows),
        "robot_rows": [s.xi for s in shared],
        "ids": [s.N for s in shared],
        "stage_two_at": tracker.stage_two_at,
        **milestones,
        "phases": phase_durations(
            {**milestones, "stage_two_at": tracker.stage_two_at}, tracker.time_to_form
        ),
        "psi": [s.psi for s in shared],
    }
