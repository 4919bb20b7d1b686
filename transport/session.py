"""Session configuration: the world is the hub, agents and tools are its clients.

The world opens a Zenoh router that listens on ``tcp/127.0.0.1:<free port>`` (or any
endpoints given); every agent, the launcher and any tool connect to it as clients, so
every message goes through the world's session and nothing else on the network joins:
multicast and gossip scouting are off.

Security is Zenoh's own (docs/security.md): the hub checks each client's user name and
password (``transport/auth/usrpwd`` with a dictionary file), applies per-user access
control (``access_control``, built by `transport.security`), and may listen on TLS
endpoints with mutual authentication (``transport/link/tls``).
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import zenoh

from zenform.transport.errors import TransportError

Mode = Literal["router", "client"]
LOOPBACK = "127.0.0.1"
_ENDPOINT = re.compile(r"(tcp|udp|quic|tls|unixsock-stream|ws)/\S+")
_HOST_PORT = re.compile(r"(?:tcp|tls|quic|udp|ws)/\[?([^\]]+?)\]?:(\d+)(?:[#?].*)?")
PROBE_TIMEOUT = 1.0  # s: how long a refused client waits to tell "refused" from "no hub"


@dataclass(frozen=True)
class Login:
    """A user name and password for Zenoh's usrpwd authentication."""

    user: str
    password: str


@dataclass(frozen=True)
class Tls:
    """The files of one TLS identity (PEM), all signed by one certificate authority.

    Attributes:
        ca: the authority's certificate: what the other side's certificate must chain to.
        certificate: this side's certificate.
        key: this side's private key.
    """

    ca: Path
    certificate: Path
    key: Path


@dataclass(frozen=True)
class Security:
    """What a session proves and checks.

    Attributes:
        login: this session's user name and password (a client), or None.
        users_file: the hub's ``user:password`` dictionary; set on the hub only.
        access_control: the hub's Zenoh ``access_control`` section as JSON text.
        tls: this session's TLS identity, for ``tls/`` endpoints (mutual on the hub).
        downsampling: the hub's Zenoh ``downsampling`` section as JSON text: the most
            messages a second each client may put on its keys (`transport.security`).
    """

    login: Login | None = None
    users_file: Path | None = None
    access_control: str | None = None
    tls: Tls | None = None
    downsampling: str | None = None


INSECURE = Security()


@dataclass(frozen=True)
class Endpoints:
    """Where a session listens or connects.

    Attributes:
        mode: ``"router"`` for the world (the hub), ``"client"`` for everyone else.
        listen: endpoints to listen on, e.g. ``"tcp/127.0.0.1:7447"``.
        connect: endpoints to connect to.
        timeout: seconds a client keeps trying to reach its endpoints when opening.
        security: credentials, access control and TLS (none by default).
    """

    mode: Mode
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    timeout: float = 30.0
    security: Security = INSECURE

    def __post_init__(self) -> None:
        for endpoint in (*self.listen, *self.connect):
            check_endpoint(endpoint)
            if endpoint.startswith("tls/") and self.security.tls is None:
                raise TransportError(f"endpoint {endpoint}: a tls/ endpoint needs certificates")
        if self.mode == "client" and not self.connect:
            raise TransportError("a client needs at least one endpoint to connect to")
        if self.mode == "router" and not self.listen:
            raise TransportError("the hub needs at least one endpoint to listen on")


def check_endpoint(endpoint: str) -> None:
    """Raise a TransportError unless `endpoint` reads like a Zenoh endpoint."""
    if not _ENDPOINT.fullmatch(endpoint):
        raise TransportError(f"endpoint {endpoint!r}: expected e.g. 'tcp/127.0.0.1:7447'")


def hub(*listen: str, security: Security = INSECURE) -> Endpoints:
    """The world's session: a router listening on `listen`."""
    return Endpoints("router", listen=tuple(listen), security=security)


def client(*connect: str, timeout: float = 30.0, security: Security = INSECURE) -> Endpoints:
    """A client session of the hub at `connect`."""
    return Endpoints("client", connect=tuple(connect), timeout=timeout, security=security)


def loopback(port: int) -> str:
    """The loopback TCP endpoint on `port`."""
    return f"tcp/{LOOPBACK}:{port}"


def is_loopback(endpoint: str) -> bool:
    """Whether `endpoint` names a loopback address (127.0.0.0/8, ::1, localhost)."""
    m = _HOST_PORT.fullmatch(endpoint)
    if m is None:
        return endpoint.startswith("unixsock-stream/")
    host = m[1]
    return host == "localhost" or host == "::1" or host.startswith("127.")


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def zenoh_config(endpoints: Endpoints) -> zenoh.Config:
    """The Zenoh config of a session."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(endpoints.mode))
    config.insert_json5("listen/endpoints", json.dumps(list(endpoints.listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(endpoints.connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    # Every payload goes over the network link anyway; Zenoh's shared-memory transport
    # costs an idle session ~1.4 ms of CPU a second (its watchdog threads), x N agents.
    config.insert_json5("transport/shared_memory/enabled", "false")
    if endpoints.mode == "client":
        # Keep retrying the hub until the timeout instead of failing at once: an agent
        # may be started a moment before the world listens.
        config.insert_json5("connect/timeout_ms", str(int(endpoints.timeout * 1000)))
        config.insert_json5("connect/exit_on_failure", "true")
    _secure(config, endpoints)
    return config


def _secure(config: zenoh.Config, endpoints: Endpoints) -> None:
    security = endpoints.security
    usrpwd: dict[str, str] = {}
    if security.login is not None:
        usrpwd = {"user": security.login.user, "password": security.login.password}
    if security.users_file is not None:
        usrpwd["dictionary_file"] = str(security.users_file)
    if usrpwd:
        config.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if security.access_control is not None:
        config.insert_json5("access_control", security.access_control)
    if security.downsampling is not None:
        config.insert_json5("downsampling", security.downsampling)
    if security.tls is not None:
        tls = security.tls
        side = "listen" if endpoints.mode == "router" else "connect"
        settings = {
            "root_ca_certificate": str(tls.ca),
            f"{side}_certificate": str(tls.certificate),
            f"{side}_private_key": str(tls.key),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
        config.insert_json5("transport/link/tls", json.dumps(settings))


def _reachable(endpoint: str) -> bool:
    """Whether something accepts TCP connections at `endpoint`'s address."""
    m = _HOST_PORT.fullmatch(endpoint)
    if m is None:
        return False
    try:
        with socket.create_connection((m[1], int(m[2])), timeout=PROBE_TIMEOUT):
            return True
    except OSError:
        return False


def open_session(endpoints: Endpoints) -> zenoh.Session:
    """Open a Zenoh session; a failure is a TransportError naming the endpoints."""
    try:
        return zenoh.open(zenoh_config(endpoints))
    except zenoh.ZError as exc:
        where = ", ".join(endpoints.listen or endpoints.connect)
        verb = "listen on" if endpoints.mode == "router" else "connect to"
        reason = str(exc).split(" at /", 1)[0]  # Zenoh appends its own source location
        if endpoints.mode == "client" and any(map(_reachable, endpoints.connect)):
            # Zenoh says the same for a refused login as for no hub at all: tell them apart.
            who = endpoints.security.login
            reason = (
                "the hub is there but refused the session: "
                + (
                    f"user {who.user!r} unknown or wrong password"
                    if who
                    else "it needs credentials"
                )
                + " (or it does not accept this certificate)"
            )
        raise TransportError(f"cannot {verb} {where}: {reason}") from exc
