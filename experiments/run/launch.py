"""`zenform launch`, `zenform world`, `zenform agent`: the distributed run as processes.

The launcher picks a free loopback port, starts the world (the Zenoh hub) and waits for
its ready line, starts the agent processes (one per robot, or `run.agents_per_process`
robots each), waits for every liveliness token,
shows progress from the world's snapshot queryable, and ends everything: at the end of
the run, on Ctrl-C / SIGTERM, or when a child dies unexpectedly (named, with its exit
code). Every child is gone within `STOP_DEADLINE` seconds; the world writes the log and
summary.json, and the launcher adds the process ids to it.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
import os
import queue
import re
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import uvloop

from zenform.agents.lawload import import_root
from zenform.agents.runtime import LOG_PREFIX
from zenform.experiments.errors import ExperimentError
from zenform.experiments.progress import Progress
from zenform.experiments.run import rundir
from zenform.experiments.run.config import Config
from zenform.experiments.run.fleet import (
    INSECURE_WARNING,
    STOP_DEADLINE,
    Access,
    Child,
    Children,
    agent_argv,
    process_groups,
    read_lines,
    robots_label,
    wait_until,
)
from zenform.experiments.run.laws import is_lattice, load_law
from zenform.experiments.run.nemesis import Nemesis
from zenform.experiments.run.plots import plot_trajectories
from zenform.experiments.run.scenario import channel_of, clocks_of, outages_of, variant_of
from zenform.experiments.run.simulate import (
    FINAL_TOLERANCE,
    MAX_TRAJECTORY_FLOATS,
    initial_conditions,
    law_params,
    law_robots,
    log_policy,
    params_dict,
    summarise,
)
from zenform.experiments.run.timing import run_timing
from zenform.transport import codec
from zenform.transport.bridge import open_bridge
from zenform.transport.errors import TransportError
from zenform.transport.keys import Keys, robot_of
from zenform.transport.security import (
    OBSERVER_USER,
    WORLD_USER,
    Credentials,
    access_control,
    read_credentials,
    write_credentials,
    write_private,
)
from zenform.transport.session import Security, client, free_port, loopback
from zenform.world.broker import Broker, BrokerSettings
from zenform.world.laws import RectangleRobots, Robots
from zenform.world.runlog import LOG_NAME, read_log
from zenform.world.tracking import RunTracker

READY = "zenform-world ready"  # the world's first line on stdout once it listens
POLL = 0.25  # wall s between looks at the children and the world's snapshot
STDERR_NAME = "stderr.log"  # every child's stderr
PORT_ATTEMPTS = 3  # free ports tried for the world
LAUNCH_NAME = "launch.json"  # the run's name and endpoint, written at the start
CREDENTIALS_NAME = "credentials.json"  # the run's passwords (0600), removed at the end
USERS_NAME = "users"  # the hub's user:password dictionary, in a private temporary directory


class LaunchError(ExperimentError):
    """A launched run failed: a process died or did not come up."""


# --------------------------------------------------------------------------- the world


def broker_settings(
    config: Config,
    run: str,
    listen: Sequence[str],
    out: Path | None,
    security: Security | None = None,
    parent_pid: int | None = None,
    rate_limit: bool = True,
) -> BrokerSettings:
    """The broker's settings for `config` (a ConfigError for a start that cannot be had)."""
    n, T = config.swarm.n, config.params.T
    steps = max(1, math.ceil(config.run.duration / T))
    initial = initial_conditions(config)
    robots: Robots
    if is_lattice(config.agent.law):
        law = law_params(config)
        robots = RectangleRobots(law, variant_of(config))
        tolerance = FINAL_TOLERANCE * min(law.s1, law.s2)
    else:
        robots, tolerance = law_robots(config), 0.0
    return BrokerSettings(
        run=run,
        mode=config.run.mode,
        robots=robots,
        r=config.params.r,
        initial=initial,
        duration=config.run.duration,
        stop_when_formed=config.run.stop_when_formed,
        final_tolerance=tolerance,
        speed=config.run.speed,
        metric_period=config.run.metric_period,
        step_timeout=config.run.step_timeout,
        start_timeout=config.run.start_timeout,
        listen=tuple(listen),
        log_path=out / LOG_NAME if out is not None else None,
        log_policy=log_policy(config, initial),
        stride=max(1, steps * n * 2 // MAX_TRAJECTORY_FLOATS),
        clocks=clocks_of(config),
        engine=config.agent.engine,
        security=security if security is not None else Security(),
        count_refusals=security is not None and security.users_file is not None,
        parent_pid=parent_pid,
        rate_limit=rate_limit,
    )


def hub_security(access: Access, run: str, n: int, users_file: Path) -> Security:
    """The hub's security: the run's users and their access control (None if insecure)."""
    tls = access.tls_identity(WORLD_USER)
    if access.credentials is None:
        return Security(tls=tls)
    try:
        credentials = read_credentials(access.credentials)
        world = credentials.login(WORLD_USER, access.credentials)
    except TransportError as exc:
        raise ExperimentError(str(exc)) from None
    write_private(users_file, credentials.dictionary())
    rules = access_control(Keys(run), n, tls=tls is not None)
    return Security(login=world, users_file=users_file, access_control=json.dumps(rules), tls=tls)


def security_summary(access: Access, refused: dict[str, Any] | None) -> dict[str, Any]:
    """summary.json's ``security``: what protected the run and what the hub refused."""
    return {
        "auth": "none" if access.insecure else "usrpwd",
        "access_control": not access.insecure,
        "tls": access.tls is not None,
        "insecure": access.insecure,
        "refused": refused,
    }


def run_world(
    config: Config,
    out: Path,
    listen: Sequence[str],
    run: str,
    quiet: bool = True,
    access: Access | None = None,
    parent_pid: int | None = None,
    rate_limit: bool = True,
) -> dict[str, Any]:
    """Serve one run as the world process; writes the log, summary.json and the plot."""
    access = access if access is not None else Access()
    out = rundir.prepare(out, config)
    with tempfile.TemporaryDirectory(prefix="zenform-hub-") as private:  # 0700
        security = hub_security(access, run, config.swarm.n, Path(private) / USERS_NAME)
        settings = broker_settings(config, run, listen, out, security, parent_pid, rate_limit)
        return _serve(config, out, settings, access, quiet)


def _serve(
    config: Config, out: Path, settings: BrokerSettings, access: Access, quiet: bool
) -> dict[str, Any]:
    run, listen = settings.run, settings.listen
    ic = settings.initial
    progress = None if quiet else Progress()
    log_head = {
        "kind": "run",
        "schema": 1,
        "n": ic.n,
        "mode": config.run.mode,
        "seed": config.seed,
        "name": config.name,
        "run": run,
        "params": params_dict(config),
    }
    if not is_lattice(config.agent.law):
        log_head["law"] = config.agent.law
    if not settings.log_policy.full:  # a full log's run record is what it always was
        log_head["log"] = settings.log_policy.as_record()

    def ready() -> None:
        print(f"{READY} {run} {' '.join(listen)}", flush=True)

    def status(snap: dict[str, Any]) -> None:
        if progress is not None:
            progress.update(status_line(snap, None))

    broker = Broker(settings, channel=channel_of(config), status=status)
    if broker.log is not None:
        broker.log.write(log_head)
    try:
        result = uvloop.run(broker.run(ready))
    finally:
        if progress is not None:
            progress.close()
    tracker = result.tracker
    summary = summarise(
        config,
        config.run.mode,
        result.steps,
        result.t,
        result.positions,
        result.shared,
        tracker,
        result.reason,
        result.rejected,
    )
    summary["wall_seconds"] = result.wall_seconds
    summary["security"] = security_summary(access, result.refused)
    if result.error is not None:
        summary["error"] = result.error
    rundir.write_summary(out, summary)
    if result.reason == "orphaned":  # the launcher is gone: end quickly, log and summary done
        return summary
    tracker.trajectory.append(result.positions.copy())
    fit = tracker.fit if isinstance(tracker, RunTracker) else None
    _plot(config, out, summary, np.stack(tracker.trajectory), fit.sites if fit else None)
    return summary


def _plot(
    config: Config, out: Path, summary: dict[str, Any], trajectory: np.ndarray, sites: Any
) -> None:
    if "rows" in summary:  # the rectangle law's
        shape = f"K̄ = {summary['K']}, rows {'-'.join(str(r) for r in summary['rows'])}"
    else:
        shape = f"law {summary['law']}"
    title = (
        f"{config.name} ({summary['mode']}): n = {config.swarm.n}, {shape}, "
        f"{'formed' if summary['formed'] else 'not formed'}, t = {summary['final_time']:.1f} s"
    )
    plot_trajectories(
        trajectory,
        out / rundir.TRAJECTORIES_NAME,
        title,
        sites=sites if summary["formed"] else None,
    )


# --------------------------------------------------------------------------- launcher


def law_env(config: Config) -> dict[str, str] | None:
    """The environment of a run's processes: a law of the user's own on their path.

    Each process imports the law by its name; the world and the robots start in other
    directories than the one it was found from (the config's, the working one).
    """
    root = law_path(config)
    if root is None:
        return None
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def law_path(config: Config) -> str | None:
    """The directory a law of the user's own was imported from (None: Python finds it)."""
    if is_lattice(config.agent.law):
        return None
    return import_root(load_law(config.agent.law, config.source))


def run_name(config: Config) -> str:
    """A run name unique to this launch, so that runs on one machine never mix."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "-", config.name).strip("-") or "run"
    return f"{stem}-{os.getpid()}-{secrets.token_hex(3)}"


def status_line(snap: dict[str, Any], rate: float | None) -> str:
    """The live progress line of a launched run."""
    error = snap.get("error")
    shown = f"{error:8.4f}" if isinstance(error, float) else "       —"  # before the first metric
    stages = (
        f"  stage 1: {snap['stage1']:3d}  stage 2: {snap.get('stage2', 0):3d}"
        if "stage1" in snap  # the rectangle law's
        else ""
    )
    text = (
        f"t = {snap.get('t', 0.0):7.1f} / {snap.get('duration', 0.0):.0f} s{stages}"
        f"  error {shown} m"
        f"  {'formed' if snap.get('formed') else '      '}"
    )
    if rate is not None:
        text += f"  {rate:8.0f} msg/s"
    return text


@dataclass
class _Launch:
    config: Config
    out: Path
    run: str
    endpoint: str
    children: Children
    world: Child
    agents: list[Child]
    progress: Progress | None
    nemesis: Nemesis | None = None
    observer: Security = field(default_factory=Security)  # the monitor's login
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    failure: str | None = None
    clock: tuple[float, float] | None = None  # the world's (wall0, speed) once it started

    def sim_time(self) -> float | None:
        """The run's simulated time now, or None before it started."""
        if self.clock is None:
            return None
        wall0, speed = self.clock
        return max(0.0, (time.time() - wall0) * speed)


async def _monitor(launch: _Launch) -> str:
    """Wait for every robot's token, then watch the run until it ends; returns why."""
    keys = Keys(launch.run)
    n = launch.config.swarm.n
    alive: set[int] = set()
    everyone = asyncio.Event()

    def on_token(key: str, up: bool) -> None:
        robot = robot_of(key)
        if robot is None:
            return
        if up:
            alive.add(robot)
        else:
            alive.discard(robot)
        if len(alive) == n:
            everyone.set()

    def on_control(_key: str, data: bytes) -> None:
        with contextlib.suppress(codec.Rejected):
            msg = codec.decode_control(data)
            if msg.command == "start":
                launch.clock = (msg.wall0, msg.speed)

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, launch.stop.set)
    try:
        timeout = launch.config.run.start_timeout
        endpoints = client(launch.endpoint, timeout=timeout, security=launch.observer)
        async with open_bridge(endpoints) as bridge:
            bridge.watch_liveliness(keys.all_agents_alive, on_token)
            bridge.subscribe(keys.control, on_control, codec.MAX_SMALL_BYTES)
            deadline = time.monotonic() + timeout
            while not everyone.is_set():
                if launch.stop.is_set():
                    return "interrupted"
                if (dead := _dead_child(launch)) is not None:
                    return dead
                if time.monotonic() > deadline:
                    missing = sorted(set(range(n)) - alive)
                    ids = ", ".join(map(str, missing))
                    launch.failure = f"robots {ids} did not come up within {timeout:g} s"
                    return "error"
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(everyone.wait(), POLL)
            last: tuple[float, int] | None = None
            while True:
                if launch.stop.is_set():
                    return "interrupted"
                if launch.world.process.poll() is not None:
                    code = launch.world.process.returncode
                    if code == 0:
                        return "finished"
                    launch.failure = (
                        f"the world (pid {launch.world.process.pid}) exited with code {code}"
                        + _world_error(launch.out)
                    )
                    return "error"
                if (dead := _dead_child(launch)) is not None:
                    return dead
                replies = await bridge.query(keys.snapshot, 1.0) if launch.progress else []
                if replies and launch.progress is not None:
                    with contextlib.suppress(codec.Rejected):
                        snap = codec.decode_map(replies[0], codec.MAX_DELIVERY_BYTES)
                        now, count = time.monotonic(), int(snap.get("delivered", 0))
                        rate = (count - last[1]) / (now - last[0]) if last else None
                        last = (now, count)
                        launch.progress.update(status_line(snap, rate))
                wait = POLL
                t_sim = launch.sim_time()
                if launch.nemesis is not None and t_sim is not None and launch.clock:
                    launch.nemesis.act(t_sim)
                    due = launch.nemesis.next_at()
                    if due is not None:
                        wait = min(POLL, max(0.0, (due - t_sim) / launch.clock[1]))
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(launch.stop.wait(), wait)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def _world_error(out: Path) -> str:
    """': <the error in the world's summary>', and what the robots said, or ''."""
    try:
        error = json.loads((out / rundir.SUMMARY_NAME).read_text(encoding="utf-8")).get("error")
    except (OSError, ValueError):
        return ""
    if not error:
        return ""
    said = _robot_stop_reasons(out)
    return f": {error}" + (f" (the robots' logs say: {said})" if said else "")


def _robot_stop_reasons(out: Path) -> str:
    """Why the robots of a run stopped, from their own logs: ``"stop 'x' x14, ..."``."""
    reasons: collections.Counter[str] = collections.Counter()
    for path in sorted(out.glob(f"{LOG_PREFIX}*.msgpack")):
        stops = [r for r in read_log(path).records if r.get("kind") in ("stop", "orphaned")]
        if stops:
            last = stops[-1]
            reasons[f"{last['kind']} {last.get('reason', '')!r}".strip()] += 1
    return ", ".join(f"{what} x{count}" for what, count in reasons.most_common())


def _dead_child(launch: _Launch) -> str | None:
    """Name a child that died; an agent that exits 0 was told to stop by the world."""
    for child in [launch.world, *launch.agents]:
        code = child.process.poll()
        if child.expected_exit:  # killed by the nemesis
            continue
        if code is not None and (code != 0 or child is launch.world):
            launch.failure = f"{child.name} (pid {child.process.pid}) exited with code {code}"
            return "error"
    return None


def launch(
    config: Config,
    out: Path,
    quiet: bool = False,
    insecure: bool = False,
    view: bool = False,
    tls: Path | None = None,
) -> dict[str, Any]:
    """Run `config` as a world process and its agent processes; returns the summary.

    Every run is authenticated unless `insecure`: fresh passwords for the world, each
    robot and the observer (the monitor) go to ``DIR/credentials.json`` (0600), which
    the children read and which is removed at the end. With `tls` (a directory from
    `zenform certs`), the world listens on a ``tls/`` loopback endpoint and every session
    uses mutual TLS too. With `view`, a `zenform view
    --live` process serves the run's page beside it (its address printed), stopped with
    the rest at the end.

    Raises:
        LaunchError: a process died or did not come up (the summary says so too).
        KeyboardInterrupt: on Ctrl-C, after every child is gone and the summary written.
    """
    out = rundir.prepare(out, config)
    run = run_name(config)
    credentials = out / CREDENTIALS_NAME
    access = Access(tls=tls) if insecure else Access(credentials, tls)
    if not insecure:
        write_credentials(credentials, Credentials.fresh(config.swarm.n))
    progress = None if quiet else Progress()
    groups = process_groups(range(config.swarm.n), config.run.agents_per_process)
    with open(out / STDERR_NAME, "ab") as stderr:
        children = Children(stderr, env=law_env(config))
        reason = "error"
        failure: str | None = None
        world: Child | None = None
        agents: list[Child] = []
        nemesis: Nemesis | None = None
        try:
            world, endpoint = _start_world(children, out, run, config.run.start_timeout, access)
            # Where the run can be reached while it goes (tools, the fuzz test, a shell).
            where: dict[str, object] = {"run": run, "endpoint": endpoint, "launcher": os.getpid()}
            law_root = law_path(config)
            if law_root is not None:
                where["law_path"] = law_root  # where the view finds the law, as the robots did
            if not insecure:
                where["credentials"] = str(credentials)  # the path only: the file is 0600
            rundir.write_atomic(out / LAUNCH_NAME, json.dumps(where, indent=2) + "\n")
            if insecure:
                print(INSECURE_WARNING.format(where=endpoint), file=sys.stderr)
            if not quiet:
                print(f"run {run} on {endpoint}; run directory {out}", file=sys.stderr)
            if view:
                _start_view(children, out)

            def start_agent(process: int) -> Child:
                robots = groups[process]
                argv = agent_argv(
                    robots, run, [endpoint], out, os.getpid(), config.run.start_timeout, access
                )
                return children.start(robots_label(robots), argv)

            agents.extend(start_agent(p) for p in range(len(groups)))
            outages = outages_of(config)
            if outages:
                nemesis = Nemesis(outages, agents, groups, start_agent, out)
            state = _Launch(
                config, out, run, endpoint, children, world, agents, progress, nemesis,
                observer=access.client(OBSERVER_USER),
            )  # fmt: skip
            reason = uvloop.run(_monitor(state))
            failure = state.failure
        except LaunchError as exc:
            failure = str(exc)
        except KeyboardInterrupt:
            reason = "interrupted"
        finally:
            if nemesis is not None:
                nemesis.close()
            if progress is not None:
                progress.close()
            if reason == "finished":
                wait_until(agents, time.monotonic() + STOP_DEADLINE - 0.5)
            children.stop_all(STOP_DEADLINE, first=world)
            credentials.unlink(missing_ok=True)  # per run: useless, and secret, afterwards
    summary = _final_summary(config, out, world, agents, groups, failure, access)
    if nemesis is not None:
        summary["nemesis"] = nemesis.done
        rundir.write_summary(out, summary)
    if reason == "interrupted":
        raise KeyboardInterrupt
    if failure is not None:
        raise LaunchError(failure)
    return summary


def _start_view(children: Children, out: Path) -> Child:
    """Start the live view of the run on a free port and print its address.

    The view is an observer: if it fails (the port was taken meanwhile) the run goes on
    and stderr.log says why.
    """
    port = free_port()
    argv = [sys.executable, "-m", "zenform.experiments.cli", "view", "--live", str(out)]
    child = children.start("the view", [*argv, "--port", str(port)])
    print(f"view: http://127.0.0.1:{port}/", file=sys.stderr, flush=True)
    return child


def _start_world(
    children: Children, out: Path, run: str, timeout: float, access: Access
) -> tuple[Child, str]:
    """Start the world on a free loopback port and wait until it listens.

    The port is free when chosen but could be taken before the world binds it: then the
    world exits at once and another port is tried.
    """
    for attempt in range(PORT_ATTEMPTS):
        endpoint = loopback(free_port())
        if access.tls is not None:
            endpoint = endpoint.replace("tcp/", "tls/", 1)
        argv = [sys.executable, "-m", "zenform.experiments.cli", "world"]
        argv += [str(out / rundir.CONFIG_NAME)]
        argv += ["--out", str(out), "--listen", endpoint, "--run", run, "--quiet"]
        argv += [*access.argv(), "--parent-pid", str(os.getpid())]
        world = children.start("the world", argv, stdout=subprocess.PIPE)
        try:
            _await_ready(world, timeout)
            return world, endpoint
        except LaunchError:
            if world.process.poll() is None or attempt == PORT_ATTEMPTS - 1:
                raise
            children.all.remove(world)
    raise AssertionError("unreachable")


def _await_ready(world: Child, timeout: float) -> None:
    """Wait for the world's ready line (it listens then), under a deadline."""
    lines: queue.Queue[str | None] = queue.Queue()
    stdout = world.process.stdout
    if stdout is None:
        raise LaunchError("the world has no stdout")
    threading.Thread(target=read_lines, args=(stdout, lines), daemon=True).start()
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise LaunchError(f"the world did not come up within {timeout:g} s")
        try:
            line = lines.get(timeout=min(left, POLL))
        except queue.Empty:
            continue
        if line is None:
            code = world.process.wait()
            raise LaunchError(f"the world exited with code {code} before it was ready")
        if line.startswith(READY):
            return


def _final_summary(
    config: Config,
    out: Path,
    world: Child | None,
    agents: list[Child],
    groups: list[tuple[int, ...]],
    failure: str | None,
    access: Access,
) -> dict[str, Any]:
    """The world's summary.json with the processes, the timing and any failure added.

    ``processes.agents`` and ``exit_codes.agents`` are by robot id (robots that share a
    process share its pid and code); ``processes.hosts`` says which robots each agent
    process held (the last one, after a restart). Async runs get the robots' timing
    (`experiments.run.timing`).
    """
    path = out / rundir.SUMMARY_NAME
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        summary = _summary_from_log(config, out)
    held = list(zip(agents, groups, strict=False))  # fewer if the launch failed early
    summary["processes"] = {
        "world": world.process.pid if world is not None else None,
        "agents": [a.process.pid for a, robots in held for _ in robots],
        "hosts": [{"pid": a.process.pid, "robots": list(robots)} for a, robots in held],
    }
    summary["exit_codes"] = {
        "world": world.process.returncode if world is not None else None,
        "agents": [a.process.returncode for a, robots in held for _ in robots],
    }
    if config.run.mode == "async":
        timing = run_timing(out, config.params.T, config.swarm.n, latencies=False)
        summary.update(timing.summary())
    summary.setdefault("security", security_summary(access, None))
    if failure is not None:
        summary["error"] = failure
    rundir.write_summary(out, summary)
    return summary


def _summary_from_log(config: Config, out: Path) -> dict[str, Any]:
    """What can be said of a run whose world died before writing its summary."""
    log_path = out / LOG_NAME
    contents = read_log(log_path) if log_path.exists() else None
    poses = list(contents.of_kind("pose")) if contents is not None else []
    metrics = list(contents.of_kind("metric")) if contents is not None else []
    last = poses[-1] if poses else None
    return {
        "name": config.name,
        "n": config.swarm.n,
        "mode": config.run.mode,
        "seed": config.seed,
        "K": metrics[-1].get("K") if metrics else None,  # another law logs no K
        "formed": bool(metrics and metrics[-1]["formed"]),
        "formation_error": metrics[-1]["error"] if metrics else None,
        "time_to_form": next((m["t"] for m in metrics if m["formed"]), None),
        "steps": last["k"] if last else 0,
        "final_time": last["t"] if last else 0.0,
        "stop_reason": "error",
        "final_positions": [list(p) for p in zip(last["x"], last["y"], strict=True)]
        if last
        else [],
        "rows": [],
        "messages": {"sent": 0, "delivered": 0, "dropped": 0, "rejected": {}, "rejected_total": 0},
        "params": params_dict(config),
        "log_bytes_read": contents.bytes_read if contents is not None else 0,
    }
