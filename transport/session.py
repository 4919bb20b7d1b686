"""Session configuration: the world is the hub on loopback, agents are its clients.

The world opens a Zenoh router that listens on ``tcp/127.0.0.1:<free port>`` (or any
endpoints given); every agent, the launcher and any tool connect to it as clients, so
every message goes through the world's session and nothing else on the network joins:
multicast and gossip scouting are off.
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass
from typing import Literal

import zenoh

from transport.errors import TransportError

Mode = Literal["router", "client"]
LOOPBACK = "127.0.0.1"
_ENDPOINT = re.compile(r"(tcp|udp|quic|tls|unixsock-stream|ws)/\S+")


@dataclass(frozen=True)
class Endpoints:
    """Where a session listens or connects.

    Attributes:
        mode: ``"router"`` for the world (the hub), ``"client"`` for everyone else.
        listen: endpoints to listen on, e.g. ``"tcp/127.0.0.1:7447"``.
        connect: endpoints to connect to.
        timeout: seconds a client keeps trying to reach its endpoints when opening.
    """

    mode: Mode
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    timeout: float = 30.0

    def __post_init__(self) -> None:
        for endpoint in (*self.listen, *self.connect):
            if not _ENDPOINT.fullmatch(endpoint):
                raise TransportError(f"endpoint {endpoint!r}: expected e.g. 'tcp/127.0.0.1:7447'")
        if self.mode == "client" and not self.connect:
            raise TransportError("a client needs at least one endpoint to connect to")
        if self.mode == "router" and not self.listen:
            raise TransportError("the hub needs at least one endpoint to listen on")


def hub(*listen: str) -> Endpoints:
    """The world's session: a router listening on `listen`."""
    return Endpoints("router", listen=tuple(listen))


def client(*connect: str, timeout: float = 30.0) -> Endpoints:
    """A client session of the hub at `connect`."""
    return Endpoints("client", connect=tuple(connect), timeout=timeout)


def loopback(port: int) -> str:
    """The loopback TCP endpoint on `port`."""
    return f"tcp/{LOOPBACK}:{port}"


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
    if endpoints.mode == "client":
        # Keep retrying the hub until the timeout instead of failing at once: an agent
        # may be started a moment before the world listens.
        config.insert_json5("connect/timeout_ms", str(int(endpoints.timeout * 1000)))
        config.insert_json5("connect/exit_on_failure", "true")
    return config


def open_session(endpoints: Endpoints) -> zenoh.Session:
    """Open a Zenoh session; a failure is a TransportError naming the endpoints."""
    try:
        return zenoh.open(zenoh_config(endpoints))
    except zenoh.ZError as exc:
        where = ", ".join(endpoints.listen or endpoints.connect)
        verb = "listen on" if endpoints.mode == "router" else "connect to"
        reason = str(exc).split(" at /", 1)[0]  # Zenoh appends its own source location
        raise TransportError(f"cannot {verb} {where}: {reason}") from exc
