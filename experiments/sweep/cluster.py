"""The runs of a sweep on a Dask distributed cluster (`zenform sweep --scheduler`).

A user starts ``dask scheduler`` on one machine and ``dask worker tcp://HOST:8786`` on
each of the others (every one with the same zenform installed); the sweep's client, on
any machine that reaches the scheduler, submits one task per run and appends each row
to results.jsonl itself, as :func:`experiments.sweep.grid.run_sweep` does with its local pool.

Dask's scheduler reschedules the tasks of a worker that dies: the run it was doing and
any run waiting on it (up to ``distributed.scheduler.allowed-failures`` deaths per run,
3 by default, after which the run fails with ``KilledWorker``: it is left out, named in
the sweep's last line, and a rerun does it). No ``retries=`` is asked for, because a
run's own exception is already a row (:func:`experiments.sweep.grid.execute_run` catches it)
and running it again would raise it again. When the client loses the scheduler, Dask
cancels every task of the client: the sweep stops there with the rows it has.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import contextlib
import importlib.metadata
import logging
import socket
import uuid
from collections.abc import Iterator
from typing import Any, Final

import dask
from dask.utils import parse_timedelta
from distributed import Client, KilledWorker
from distributed.comm import connect
from distributed.comm.addressing import get_address_host_port, parse_address

from zenform.experiments.errors import ExperimentError
from zenform.experiments.sweep.grid import RunFailure, RunTask, execute_run

__all__ = ["SCHEMES", "ClusterRunner", "check_address", "open_cluster"]

SCHEMES: Final = ("tcp",)
"""The transports a ``--scheduler`` address may name (the one tested)."""

HANDSHAKE_GRACE_S: Final = 1.0  # past Dask's connect timeout, so that its message comes first
PACKAGE: Final = "zenform"  # the distribution every worker must have, in this version


def check_address(address: str) -> str:
    """Check that ``address`` is a scheduler address, ``tcp://HOST:PORT``.

    Args:
        address: The ``--scheduler`` text.

    Returns:
        ``address``.

    Raises:
        ExperimentError: It has another scheme, or no host or port.
    """
    expected = f"--scheduler: expected {' or '.join(s + '://HOST:PORT' for s in SCHEMES)}"
    try:
        scheme, _ = parse_address(address, strict=True)
        host, _ = get_address_host_port(address, strict=True)
    except (ValueError, TypeError) as exc:
        raise ExperimentError(f"{expected}, got {address!r}") from exc
    if scheme not in SCHEMES or not host:
        raise ExperimentError(f"{expected}, got {address!r}")
    return address


def _resolve(address: str) -> None:
    """Raise at once for a host name that does not resolve (Dask would retry it for 30 s)."""
    host, port = get_address_host_port(address, strict=True)
    try:
        socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        message = f"--scheduler {address}: cannot resolve host {host!r} ({exc})"
        raise ExperimentError(message) from exc


async def _handshake(address: str, timeout_s: float) -> None:
    """Open and close one Dask connection to ``address``, all within ``timeout_s``.

    Dask's own timeout does not cover a server that accepts the connection and never
    answers (an HTTP server, say): a client would wait for it forever.
    """
    comm = await asyncio.wait_for(
        connect(address, timeout=timeout_s), timeout_s + HANDSHAKE_GRACE_S
    )
    await comm.close()


class _DropBelowCritical(logging.Filter):
    """Drops Dask's own log records: the sweep says in one line what went wrong."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.CRITICAL


@contextlib.contextmanager
def _quiet_dask_logs() -> Iterator[None]:
    """Keep Dask's client-side logs (tracebacks of a closing connection) off stderr."""
    handlers = logging.getLogger("distributed").handlers
    quiet = _DropBelowCritical()
    for handler in handlers:
        handler.addFilter(quiet)
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(quiet)


@contextlib.contextmanager
def open_cluster(address: str) -> Iterator[ClusterRunner]:
    """Connect to a Dask scheduler; disconnect (dropping the runs left) on leaving.

    Connecting checks that the scheduler answers and that every worker already there has
    this version of zenform; a worker that joins later is not checked.

    Args:
        address: The scheduler, ``tcp://HOST:PORT``.

    Yields:
        The runner of the sweep's runs on that cluster.

    Raises:
        ExperimentError: ``address`` is malformed, its host does not resolve, the
            scheduler cannot be reached within Dask's connect timeout
            (``distributed.comm.timeouts.connect``, 30 s by default), or a worker has no
            zenform or another version of it.
    """
    check_address(address)
    _resolve(address)
    with _quiet_dask_logs():
        timeout_s = parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), "s")
        try:
            asyncio.run(_handshake(address, timeout_s))
            client = Client(address, set_as_default=False)
        except OSError as exc:  # a timeout is an OSError too
            why = str(exc) or f"no Dask handshake within {timeout_s + HANDSHAKE_GRACE_S:g} s"
            raise ExperimentError(
                f"--scheduler {address}: cannot reach the Dask scheduler ({why})"
            ) from exc
        try:
            _check_workers(client, address)
            yield ClusterRunner(client, address)
        finally:
            client.close()


def _check_workers(client: Client, address: str) -> None:
    """Raise unless every connected worker has this machine's version of zenform."""
    try:
        wanted = importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return  # run from a source tree, not installed: no version to compare
    found = client.run(importlib.metadata.version, PACKAGE, on_error="return")
    for worker, version in sorted(found.items()):
        if isinstance(version, importlib.metadata.PackageNotFoundError):
            raise ExperimentError(f"--scheduler {address}: worker {worker} has no {PACKAGE}")
        if isinstance(version, BaseException):
            continue  # a worker going away: the scheduler drops it, its runs go elsewhere
        if version != wanted:
            raise ExperimentError(
                f"--scheduler {address}: worker {worker} has {PACKAGE} {version}, this "
                f"machine {wanted}: install the same version everywhere"
            )


class ClusterRunner:
    """Runs of a sweep as tasks of a Dask cluster, one task per run (see :func:`open_cluster`).

    Args:
        client: A connected client.
        address: Its scheduler's address (for messages).
    """

    def __init__(self, client: Client, address: str) -> None:
        self.address = address
        self._client = client
        self._executor = client.get_executor(pure=False)
        self._token = uuid.uuid4().hex[:8]  # task keys of this sweep, unlike any other's
        self._submitted = 0

    def submit(self, task: RunTask) -> cf.Future[dict[str, Any]]:
        """Send one run to the cluster.

        Args:
            task: The run.

        Returns:
            Its future: the run's row.
        """
        key = f"zenform/{task.cell.id}/seed-{task.seed}/{self._token}"
        # in the order given (seed by seed), as the local pool takes them
        self._submitted += 1
        return self._executor.submit(execute_run, task, key=key, priority=-self._submitted)

    def failure(self, future: cf.Future[dict[str, Any]]) -> RunFailure:
        """What stopped a run that ended without a row.

        Args:
            future: A done future of :meth:`submit` that was cancelled or raised.

        Returns:
            A cancelled run is fatal (the client lost the scheduler, or the cluster
            dropped the sweep's tasks: every other run goes the same way); an exception
            (``KilledWorker``: the run's workers died too often) loses only that run.
        """
        if future.cancelled():
            if self._client.status != "running":
                return RunFailure(f"lost the Dask scheduler {self.address}", fatal=True)
            return RunFailure(f"the Dask scheduler {self.address} cancelled the runs", fatal=True)
        exc = future.exception()
        if isinstance(exc, KilledWorker):
            times = "once" if exc.allowed_failures == 0 else f"{exc.allowed_failures + 1} times"
            return RunFailure(f"its worker died {times} (KilledWorker)", fatal=False)
        text = " ".join(f"{type(exc).__name__}: {exc}".split())
        if isinstance(exc, ModuleNotFoundError):
            text += " (is zenform installed on every Dask worker?)"
        return RunFailure(text, fatal=False)

    def interrupt(self, futures: list[cf.Future[dict[str, Any]]]) -> None:
        """Drop the runs not yet done (Ctrl-C); a worker finishes the run it is in.

        Args:
            futures: Every future of :meth:`submit`.
        """
        for future in futures:
            future.cancel()
