"""`zenform sim`: run the in-process synchronous simulator on a config.

Builds the law's parameters and the initial conditions from a config, steps the
Simulator, evaluates Definition 2.1 every `run.metric_period`, streams the log, and
returns the summary of the run-directory contract.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.law import LawParams
from agents.state import STAGE_RECTANGLE, AgentState
from experiments import rundir
from experiments.config import Config
from experiments.errors import ConfigError
from experiments.plots import plot_trajectories
from experiments.progress import Progress
from world.errors import InitialConditionError
from world.formation import FORMED_TOLERANCE, LatticeFit, fit_lattice, is_formed
from world.initial import InitialConditions, draw_initial
from world.runlog import (
    DELIVERED,
    LOG_NAME,
    LogWriter,
    agents_record,
    deliveries_record,
    pose_record,
)
from world.sim import Simulator, SwarmSnapshot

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


def check_sim_supported(config: Config) -> None:
    """Stop with a ConfigError if the config asks for faults or clocks `sim` cannot run.

    The fault channel and unsynchronised clocks are not built yet; `sim` runs the
    paper's fault-free synchronous system and refuses rather than ignore a setting.
    """
    expected = "0 (faults and clocks are not implemented yet: sim runs the fault-free paper system)"
    for section, values in (("faults", config.faults), ("clocks", config.clocks)):
        for key in ("loss", "delay", "jitter", "duplicate", "reorder", "skew"):
            value = getattr(values, key, 0.0)
            if value != 0.0:
                raise ConfigError(config.source, f"{section}.{key}", expected, value)
    if config.clocks.phase != "aligned":
        raise ConfigError(
            config.source,
            "clocks.phase",
            '"aligned" (clocks not implemented yet)',
            config.clocks.phase,
        )


def consensus_K(states: list[AgentState]) -> int | None:
    """K̄ if every robot holds the same K, else None."""
    first = states[0].shared.K
    return first if all(s.shared.K == first for s in states) else None


@dataclass
class _Tracker:
    """What a run accumulates while it steps."""

    config: Config
    log: LogWriter | None
    stride: int
    trajectory: list[np.ndarray] = field(default_factory=list)
    sent: int = 0
    delivered: int = 0
    disconnected_at: float | None = None
    stage_two_at: float | None = None
    time_to_form: float | None = None
    fit: LatticeFit | None = None
    formed: bool = False
    measured_at: int = -1  # step of the last measurement
    centroids: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, centroid)

    def observe(self, snap: SwarmSnapshot) -> None:
        n = len(snap.states)
        self.sent += n
        self.delivered += snap.links.links
        if self.disconnected_at is None and not snap.links.connected():
            self.disconnected_at = snap.t
        if self.stage_two_at is None and any(
            s.shared.stage == STAGE_RECTANGLE for s in snap.states
        ):
            self.stage_two_at = snap.t
        if snap.k % self.stride == 0:
            self.trajectory.append(snap.positions.copy())
        if self.log is not None:
            links = snap.links
            self.log.write(pose_record(snap.k, snap.t, snap.positions))
            self.log.write(agents_record(snap.k, snap.t, [s.shared for s in snap.states]))
            self.log.write(
                deliveries_record(
                    snap.k, snap.t, links.senders, links.receivers, [DELIVERED] * links.links
                )
            )

    def measure(self, sim: Simulator) -> LatticeFit:
        p = self.config.params
        t, positions, states = sim.t, sim.positions, sim.states
        agreed = consensus_K(states)
        K = (
            agreed
            if agreed is not None
            else collections.Counter(s.shared.K for s in states).most_common(1)[0][0]
        )
        fit = fit_lattice(positions, p.s1, p.s2, min(K, len(states)))
        self.fit = fit
        self.measured_at = sim.k
        self.centroids = [*self.centroids[-1:], (t, positions.mean(axis=0))]
        self.formed = is_formed(fit, p.s1, p.s2, agreed)
        if self.formed and self.time_to_form is None:
            self.time_to_form = t
        if self.log is not None:
            self.log.write(
                {"kind": "metric", "t": t, "error": fit.error, "K": agreed, "formed": self.formed}
            )
        return fit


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
                "params": _params_dict(config),
            }
        )
    tracker = _Tracker(config, log, stride)
    reason = "duration"
    try:
        while sim.k < steps:
            sim.advance(tracker.observe)
            if sim.k % metric_every == 0 or sim.k == steps:
                fit = tracker.measure(sim)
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
        fit = tracker.measure(sim)
    if progress is not None:
        progress.update(_status(sim, fit, tracker.formed), force=True)
        progress.close()
    tracker.trajectory.append(sim.positions.copy())
    summary = _summary(config, sim, tracker, fit, reason)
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


def _params_dict(config: Config) -> dict[str, float]:
    p = config.params
    return {"s1": p.s1, "s2": p.s2, "r": p.r, "T": p.T, "v0": p.v0, "vmax": p.vmax}


def _status(sim: Simulator, fit: LatticeFit, formed: bool) -> str:
    stages = collections.Counter(s.shared.stage for s in sim.states)
    return (
        f"t = {sim.t:8.1f} s  stage 1: {stages.get(1, 0):3d}  stage 2: {stages.get(2, 0):3d}"
        f"  error {fit.error:9.4f} m  {'formed' if formed else ''}"
    )


def _summary(
    config: Config, sim: Simulator, tracker: _Tracker, fit: LatticeFit, reason: str
) -> dict[str, Any]:
    agreed = consensus_K(sim.states)
    velocity = [0.0, 0.0]
    if len(tracker.centroids) == 2:  # the swarm's centroid over the last metric period
        (t0, c0), (t1, c1) = tracker.centroids
        velocity = ((c1 - c0) / (t1 - t0)).tolist()
    return {
        "name": config.name,
        "n": config.swarm.n,
        "mode": "sim",
        "seed": config.seed,
        "K": agreed,
        "formed": tracker.formed,
        "formation_error": fit.error,
        "formed_tolerance": FORMED_TOLERANCE * min(config.params.s1, config.params.s2),
        "time_to_form": tracker.time_to_form,
        "steps": sim.k,
        "final_time": sim.t,
        "stop_reason": reason,
        "final_positions": sim.positions.tolist(),
        "rows": list(fit.rows),
        "robot_rows": [s.shared.xi for s in sim.states],
        "ids": [s.shared.N for s in sim.states],
        "stage_two_at": tracker.stage_two_at,
        "formation_velocity": velocity,
        "formation_speed": float(np.hypot(*velocity)),
        "psi": [s.shared.psi for s in sim.states],
        "connected": tracker.disconnected_at is None,
        "disconnected_at": tracker.disconnected_at,
        "messages": {
            "sent": tracker.sent,
            "delivered": tracker.delivered,
            "dropped": 0,
            "rejected": 0,
        },
        "params": _params_dict(config),
    }
