"""`zenform sim`: run the in-process synchronous simulator on a config.

Builds the law's parameters and the initial conditions from a config, steps the
Simulator, evaluates Definition 2.1 every `run.metric_period`, streams the log, and
returns the summary of the run-directory contract.
"""

from __future__ import annotations

import collections
import math
from pathlib import Path
from typing import Any

import numpy as np

from agents.law import LawParams
from agents.state import STAGE_RECTANGLE, Broadcast
from experiments import rundir
from experiments.config import Config
from experiments.errors import ConfigError
from experiments.plots import plot_trajectories
from experiments.progress import Progress
from world.errors import InitialConditionError
from world.formation import FORMED_TOLERANCE, LatticeFit
from world.initial import InitialConditions, draw_initial
from world.runlog import LOG_NAME, LogWriter, pose_record
from world.sim import Simulator, SwarmSnapshot
from world.tracking import RunTracker, consensus_K

# stop_when_formed stops once the run is formed, its error is below this fraction of
# min(s1, s2), and every robot is in stage two (with K̄ = 1 and s1 = s2 the stage-one line
# already is a lattice: the run goes on to show the algorithm fold it).
FINAL_TOLERANCE = 0.01
MAX_TRAJECTORY_FLOATS = 4_000_000  # positions kept in memory for the plot


def law_params(config: Config) -> LawParams:
    """The law's parameters from a config (agent tolerances are fractions of s1)."""
    p, a = config.params, config.agent
    return LawParams(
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
    )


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


def check_sim_supported(config: Config, phase: bool = False) -> None:
    """Stop with a ConfigError if the config asks for faults or clocks not built yet.

    The fault channel and clock skew and jitter are not built yet: `sim` runs the paper's
    fault-free synchronous system and `launch` (`phase=True`: it runs random phases)
    runs it fault-free, and both refuse rather than ignore a setting.
    """
    expected = "0 (the fault channel and clock skew/jitter are not implemented yet)"
    for section, values in (("faults", config.faults), ("clocks", config.clocks)):
        for key in ("loss", "delay", "jitter", "duplicate", "reorder", "skew"):
            value = getattr(values, key, 0.0)
            if value != 0.0:
                raise ConfigError(config.source, f"{section}.{key}", expected, value)
    if config.clocks.phase != "aligned" and not phase:
        raise ConfigError(
            config.source,
            "clocks.phase",
            '"aligned" (clocks not implemented yet)',
            config.clocks.phase,
        )


def run_sim(config: Config, out: Path | None, progress: Progress | None = None) -> dict[str, Any]:
    """Run `config` in the synchronous simulator.

    Args:
        config: a validated config.
        out: the run directory to write, or None to write nothing (sweeps).
        progress: where to show progress, or None.

    Returns:
        The summary (the dict written to summary.json).

    Raises:
        ConfigError: the config asks for what sim cannot run, or has no connected start.
    """
    check_sim_supported(config)
    ic = initial_conditions(config)
    params = law_params(config)
    sim = Simulator(params, config.params.r, ic)
    steps = max(1, math.ceil(config.run.duration / params.T - 1e-9))
    metric_every = max(1, round(config.run.metric_period / params.T))
    stride = max(1, steps * ic.n * 2 // MAX_TRAJECTORY_FLOATS)
    tol_final = FINAL_TOLERANCE * min(params.s1, params.s2)
    log = None
    if out is not None:
        out = rundir.prepare(out, config)
        log = LogWriter(out / LOG_NAME)
        log.write(
            {
                "kind": "run",
                "schema": 1,
                "n": ic.n,
                "mode": "sim",
                "seed": config.seed,
                "name": config.name,
                "params": params_dict(config),
            }
        )
    tracker = RunTracker(params.s1, params.s2, log, stride)

    def observe(snap: SwarmSnapshot) -> None:
        shared = [s.shared for s in snap.states]
        tracker.observe(snap.k, snap.t, snap.positions, shared, snap.links)

    def measure() -> LatticeFit:
        return tracker.measure(sim.k, sim.t, sim.positions, [s.shared for s in sim.states])

    reason = "duration"
    try:
        while sim.k < steps:
            sim.advance(observe)
            if sim.k % metric_every == 0 or sim.k == steps:
                fit = measure()
                if progress is not None:
                    progress.update(_status(sim, fit, tracker.formed))
                if (
                    config.run.stop_when_formed
                    and tracker.formed
                    and fit.error <= tol_final
                    and all(s.shared.stage == STAGE_RECTANGLE for s in sim.states)
                ):
                    reason = "formed"
                    break
            if log is not None:
                log.flush()
    except KeyboardInterrupt:
        reason = "interrupted"
    except BaseException:
        if log is not None:
            log.close()  # keep every step written so far
        raise

    fit = tracker.fit
    if fit is None or tracker.measured_at != sim.k:
        fit = measure()
    if progress is not None:
        progress.update(_status(sim, fit, tracker.formed), force=True)
        progress.close()
    tracker.trajectory.append(sim.positions.copy())
    summary = summarise(
        config, "sim", sim.k, sim.t, sim.positions, [s.shared for s in sim.states], tracker, reason
    )
    if log is not None:
        log.write(pose_record(sim.k, sim.t, sim.positions))
        log.write({"kind": "end", "steps": sim.k, "final_time": sim.t, "reason": reason})
        log.close()
    if out is not None:
        rundir.write_summary(out, summary)
        rows = "-".join(str(r) for r in summary["rows"])
        title = (
            f"{config.name}: n = {ic.n}, K̄ = {summary['K']}, rows {rows}, "
            f"{'formed' if summary['formed'] else 'not formed'}, t = {sim.t:.1f} s"
        )
        plot_trajectories(
            np.stack(tracker.trajectory),
            out / rundir.TRAJECTORIES_NAME,
            title,
            sites=fit.sites if summary["formed"] else None,
        )
    if reason == "interrupted":
        raise KeyboardInterrupt
    return summary


def params_dict(config: Config) -> dict[str, float]:
    """The `params` of summary.json and of the log's run record."""
    p = config.params
    return {"s1": p.s1, "s2": p.s2, "r": p.r, "T": p.T, "v0": p.v0, "vmax": p.vmax}


def _status(sim: Simulator, fit: LatticeFit, formed: bool) -> str:
    stages = collections.Counter(s.shared.stage for s in sim.states)
    return (
        f"t = {sim.t:8.1f} s  stage 1: {stages.get(1, 0):3d}  stage 2: {stages.get(2, 0):3d}"
        f"  error {fit.error:9.4f} m  {'formed' if formed else ''}"
    )


def summarise(
    config: Config,
    mode: str,
    steps: int,
    t: float,
    positions: np.ndarray,
    shared: list[Broadcast],
    tracker: RunTracker,
    reason: str,
    rejected: dict[str, int] | None = None,
) -> dict[str, Any]:
    """The summary.json of a finished run (the run-directory contract, plus extras)."""
    fit = tracker.fit
    if fit is None:
        raise ValueError("summarise needs at least one measurement")
    velocity = tracker.velocity()
    return {
        "name": config.name,
        "n": config.swarm.n,
        "mode": mode,
        "seed": config.seed,
        "K": consensus_K(shared),
        "formed": tracker.formed,
        "formation_error": fit.error,
        "formed_tolerance": FORMED_TOLERANCE * min(config.params.s1, config.params.s2),
        "time_to_form": tracker.time_to_form,
        "steps": steps,
        "final_time": t,
        "stop_reason": reason,
        "final_positions": positions.tolist(),
        "rows": list(fit.rows),
        "robot_rows": [s.xi for s in shared],
        "ids": [s.N for s in shared],
        "stage_two_at": tracker.stage_two_at,
        "formation_velocity": velocity,
        "formation_speed": float(np.hypot(*velocity)),
        "psi": [s.psi for s in shared],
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
