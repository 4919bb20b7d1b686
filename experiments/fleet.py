"""Processes of robots: `zenform agent`, and the children a launcher starts and stops.

Kept apart from the launcher so that an agent process imports only what a robot needs
(no matplotlib, no SciPy): a hundred of them share one machine in `bench/scale.py`.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import uvloop

from agents.runtime import AgentError, AgentOptions, run_agent
from experiments.errors import ExperimentError
from transport.errors import TransportError

STOP_DEADLINE = 5.0  # wall s from the stop request until every child is gone
WORLD_GRACE = 3.0  # of which the world gets this long to write its log and summary


# --------------------------------------------------------------------------- the agents


def run_agents(
    ids: Sequence[int],
    run: str,
    connect: Sequence[str],
    log_dir: Path | None,
    parent_pid: int | None,
    timeout: float,
) -> int:
    """Run robots `ids`: in this process for one id, else one child process per id."""
    if len(ids) == 1:
        options = AgentOptions(ids[0], run, tuple(connect), log_dir, parent_pid, timeout)
        try:
            return uvloop.run(run_agent(options))
        except (AgentError, TransportError) as exc:
            raise ExperimentError(str(exc)) from exc
    children = Children(None)
    code = 0
    try:
        for i in ids:
            argv = agent_argv(i, run, connect, log_dir, os.getpid(), timeout)
            children.start(f"robot {i}", argv)
        while children.running():
            children.wait_any(1.0)
        for child in children.all:
            code = code or (child.process.returncode or 0)
    except KeyboardInterrupt:
        code = 130
    finally:
        children.stop_all(STOP_DEADLINE)
    return code


def agent_argv(
    robot: int,
    run: str,
    connect: Sequence[str],
    log_dir: Path | None,
    parent_pid: int,
    timeout: float,
) -> list[str]:
    """The command line of one agent process."""
    argv = [sys.executable, "-m", "experiments.cli", "agent", "--run", run, "--id", str(robot)]
    for endpoint in connect:
        argv += ["--connect", endpoint]
    if log_dir is not None:
        argv += ["--log-dir", str(log_dir)]
    return [*argv, "--parent-pid", str(parent_pid), "--timeout", str(timeout)]


def parse_ids(texts: Sequence[str]) -> list[int]:
    """Robot ids from ``--id`` values: ``3``, ``0-6`` or ``1,4,5``."""
    ids: list[int] = []
    for text in texts:
        for part in text.split(","):
            m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
            if m is None:
                raise ExperimentError(f"--id {text!r}: expected e.g. 3, 0-6 or 1,4,5")
            lo, hi = int(m[1]), int(m[2] if m[2] is not None else m[1])
            if hi < lo:
                raise ExperimentError(f"--id {text!r}: {hi} < {lo}")
            ids.extend(range(lo, hi + 1))
    if len(set(ids)) != len(ids):
        raise ExperimentError("--id: an id is given twice")
    return ids


# --------------------------------------------------------------------------- children


@dataclass
class Child:
    """A started process and what it is."""

    name: str
    process: subprocess.Popen[bytes]
    expected_exit: bool = False


@dataclass
class Children:
    """The processes a launcher started; all of them go in `stop_all`."""

    stderr: IO[bytes] | None
    all: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: list[str], stdout: int | None = None) -> Child:
        """Spawn a process (fork+exec, before this process opens any Zenoh session)."""
        process = subprocess.Popen(
            argv,
            stdout=stdout if stdout is not None else subprocess.DEVNULL,
            stderr=self.stderr,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops them in order
        )
        child = Child(name, process)
        self.all.append(child)
        return child

    def running(self) -> list[Child]:
        """The children still running."""
        return [c for c in self.all if c.process.poll() is None]

    def wait_any(self, timeout: float) -> None:
        """Return when any child exits or after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(c.process.poll() is not None for c in self.all if not c.expected_exit):
                return
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.all[0].process.wait(min(0.05, max(0.0, deadline - time.monotonic())))

    def stop_all(self, deadline: float, first: Child | None = None) -> None:
        """Stop every child within `deadline` seconds: SIGINT, then SIGTERM, then SIGKILL."""
        end = time.monotonic() + deadline
        if first is not None and first.process.poll() is None:
            first.process.send_signal(signal.SIGINT)
            wait_until([first], time.monotonic() + min(WORLD_GRACE, deadline * 0.6))
        for child in self.running():
            with contextlib.suppress(ProcessLookupError):
                child.process.send_signal(signal.SIGTERM)
        wait_until(self.all, end - 0.3)
        for child in self.running():
            with contextlib.suppress(ProcessLookupError):
                child.process.kill()
        for child in self.all:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.process.wait(max(0.05, end - time.monotonic()))


def wait_until(children: list[Child], deadline: float) -> None:
    """Wait for `children` to exit, until the monotonic `deadline` at most."""
    for child in children:
        left = deadline - time.monotonic()
        if left <= 0:
            return
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.process.wait(left)


def read_lines(stream: IO[bytes], lines: queue.Queue[str | None]) -> None:
    """Hand each line of `stream` to `lines`, then None at its end (runs in a thread)."""
    for raw in stream:
        lines.put(raw.decode(errors="replace").rstrip("\n"))
    lines.put(None)


def child_processes(parent: int) -> dict[int, str]:
    """The live (not zombie) child processes of `parent` and their command lines (/proc)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()
            if int(fields[1]) != parent or fields[0] == "Z":
                continue
            found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue
    return found
