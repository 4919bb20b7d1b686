"""Processes of robots: `zenform agent`, and the children a launcher starts and stops.

Kept apart from the launcher so that an agent process imports only what a robot needs
(no matplotlib, no SciPy): a hundred of them share one machine in `bench/scale.py`.
A process may host several robots (``--per-process``, ``run.agents_per_process``).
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

from zenform.agents.runtime import AgentError, AgentOptions, run_robots
from zenform.experiments.errors import ExperimentError
from zenform.transport.errors import TransportError
from zenform.transport.security import read_credentials, robot_user
from zenform.transport.session import Security, Tls, is_loopback

STOP_DEADLINE = 5.0  # wall s from the stop request until every child is gone
WORLD_GRACE = 3.0  # of which the world gets this long to write its log and summary


# --------------------------------------------------------------------------- access

INSECURE_WARNING = (
    "zenform: --insecure: authentication and access control are OFF: any process that "
    "reaches {where} can read this run, pose as the world or a robot, and stop it"
)
CA_NAME = "ca.pem"  # the certificate authority's certificate in a `zenform certs` directory
CA_KEY_NAME = "ca-key.pem"


def certificate_names(user: str) -> tuple[str, str]:
    """The certificate and key file names of `user` in a `zenform certs` directory."""
    return f"{user}.pem", f"{user}-key.pem"


@dataclass(frozen=True)
class Access:
    """How a process of a run proves who it is.

    Attributes:
        credentials: the credentials file (transport.security), or None: insecure.
        tls: a directory from `zenform certs` for ``tls/`` endpoints, or None.
    """

    credentials: Path | None = None
    tls: Path | None = None

    @property
    def insecure(self) -> bool:
        """Whether authentication and access control are off."""
        return self.credentials is None

    def argv(self) -> list[str]:
        """The command-line options that hand this access to a child (paths, no secret)."""
        argv = (
            ["--insecure"] if self.credentials is None else ["--credentials", str(self.credentials)]
        )
        return argv + (["--tls", str(self.tls)] if self.tls is not None else [])

    def tls_identity(self, user: str) -> Tls | None:
        """`user`'s TLS files, or None without TLS (a one-line error for a missing file)."""
        if self.tls is None:
            return None
        cert, key = certificate_names(user)
        identity = Tls(self.tls / CA_NAME, self.tls / cert, self.tls / key)
        for path in (identity.ca, identity.certificate, identity.key):
            if not path.is_file():
                raise ExperimentError(f"--tls {self.tls}: no {path.name} (made by zenform certs)")
        return identity

    def client(self, user: str) -> Security:
        """The security of `user`'s client session."""
        if self.credentials is None:
            return Security(tls=self.tls_identity(user))
        try:
            login = read_credentials(self.credentials).login(user, self.credentials)
        except TransportError as exc:
            raise ExperimentError(str(exc)) from None
        return Security(login=login, tls=self.tls_identity(user))


def check_insecure(access: Access, endpoints: Sequence[str], allow_network: bool) -> None:
    """Refuse to run without authentication on an endpoint other hosts can reach."""
    if not access.insecure or allow_network:
        return
    exposed = [e for e in endpoints if not is_loopback(e)]
    if exposed:
        raise ExperimentError(
            f"--insecure with {exposed[0]}: anyone on the network could read and rule the "
            "run; use --credentials, or add --allow-insecure-network"
        )


# --------------------------------------------------------------------------- the agents


def run_agents(
    ids: Sequence[int],
    run: str,
    connect: Sequence[str],
    log_dir: Path | None,
    parent_pid: int | None,
    timeout: float,
    access: Access | None = None,
    per_process: int = 1,
) -> int:
    """Run robots `ids`, `per_process` to a process: here if they fit in one, else children.

    Each robot is its own agent with its own session and login whichever process holds
    it (`agents.runtime.run_robots`).
    """
    if log_dir is not None:
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ExperimentError(f"--log-dir {log_dir}: cannot make it ({exc.strerror})") from None
    access = access if access is not None else Access()
    securities = [access.client(robot_user(i)) for i in ids]  # every id's files, checked now
    groups = process_groups(ids, per_process)
    if len(groups) == 1:
        options = [
            AgentOptions(i, run, tuple(connect), log_dir, parent_pid, timeout, security)
            for i, security in zip(ids, securities, strict=True)
        ]
        try:
            return uvloop.run(run_robots(options))
        except (AgentError, TransportError) as exc:
            raise ExperimentError(str(exc)) from exc
    children = Children(None)
    code = 0
    try:
        for group in groups:
            argv = agent_argv(group, run, connect, log_dir, os.getpid(), timeout, access)
            children.start(robots_label(group), argv)
        while children.running():
            children.wait_any(1.0)
        for child in children.all:
            code = code or (child.process.returncode or 0)
    except KeyboardInterrupt:
        code = 130
    finally:
        children.stop_all(STOP_DEADLINE)
    return code


def process_groups(ids: Sequence[int], per_process: int) -> list[tuple[int, ...]]:
    """`ids` in order, `per_process` to a process (the last process may hold fewer)."""
    return [tuple(ids[at : at + per_process]) for at in range(0, len(ids), per_process)]


def ids_text(robots: Sequence[int]) -> str:
    """Robot ids as ``--id`` takes them: ``3``, ``0-6`` or ``1,4,5``."""
    lo, hi = robots[0], robots[-1]
    if len(robots) > 1 and list(robots) == list(range(lo, hi + 1)):
        return f"{lo}-{hi}"
    return ",".join(map(str, robots))


def robots_label(robots: Sequence[int]) -> str:
    """What a process of `robots` is called in messages: ``robot 3`` or ``robots 0-6``."""
    return f"robot{'s' if len(robots) > 1 else ''} {ids_text(robots)}"


def agent_argv(
    robots: Sequence[int],
    run: str,
    connect: Sequence[str],
    log_dir: Path | None,
    parent_pid: int,
    timeout: float,
    access: Access,
) -> list[str]:
    """The command line of one process of `robots` (paths to credentials, never a secret)."""
    argv = [sys.executable, "-m", "zenform.experiments.cli", "agent", "--run", run]
    argv += ["--id", ids_text(robots)]
    if len(robots) > 1:
        argv += ["--per-process", str(len(robots))]
    for endpoint in connect:
        argv += ["--connect", endpoint]
    if log_dir is not None:
        argv += ["--log-dir", str(log_dir)]
    argv += [*access.argv(), "--allow-insecure-network"] if access.insecure else access.argv()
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
    env: dict[str, str] | None = None  # every child's environment (None: this process's)

    def start(self, name: str, argv: list[str], stdout: int | None = None) -> Child:
        """Spawn a process (fork+exec, before this process opens any Zenoh session)."""
        process = subprocess.Popen(
            argv,
            stdout=stdout if stdout is not None else subprocess.DEVNULL,
            stderr=self.stderr,
            stdin=subprocess.DEVNULL,
            env=self.env,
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
