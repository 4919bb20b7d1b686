"""Who may do what in a run: user names, credentials files and the hub's access control.

Every launched run has fresh credentials: a password for the world, one per robot and
one for a read-only observer (the launcher's monitor, tools). They live in one JSON file
readable by its owner only (mode 0600); nothing secret goes on a command line. The hub
checks them with Zenoh's usrpwd authentication and enforces, per user name, Zenoh's
access control: default deny, and for each identity the messages it may send
(ingress) and receive (egress) on which keys. The world's own session is the hub, so
its messages are local to it and need no rule.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zenform.transport.errors import TransportError
from zenform.transport.keys import Keys
from zenform.transport.session import Login

WORLD_USER = "world"
OBSERVER_USER = "observer"
PASSWORD_BYTES = 24  # of randomness per password (URL-safe base64: no ':' nor newline)
FILE_MODE = 0o600
CREDENTIALS_VERSION = 1


def robot_user(robot: int) -> str:
    """Robot `robot`'s user name."""
    return f"robot-{robot}"


@dataclass(frozen=True)
class Credentials:
    """Passwords by user name, as read from or written to a credentials file.

    Attributes:
        passwords: ``(user, password)`` pairs.
    """

    passwords: tuple[tuple[str, str], ...]

    @classmethod
    def fresh(cls, n: int) -> Credentials:
        """New random passwords for the world, robots 0..n-1 and the observer."""
        users = [WORLD_USER, *(robot_user(i) for i in range(n)), OBSERVER_USER]
        return cls(tuple((u, secrets.token_urlsafe(PASSWORD_BYTES)) for u in users))

    def login(self, user: str, source: Path | None = None) -> Login:
        """The login of `user` (a TransportError naming the file if it has none)."""
        for name, password in self.passwords:
            if name == user:
                return Login(name, password)
        where = f"{source}: " if source is not None else ""
        raise TransportError(f"{where}no credentials for user {user!r}")

    def subset(self, users: set[str]) -> Credentials:
        """Only the credentials of `users` (what a host of some robots needs)."""
        return Credentials(tuple(p for p in self.passwords if p[0] in users))

    def dictionary(self) -> str:
        """The hub's usrpwd dictionary: ``user:password`` lines."""
        return "".join(f"{user}:{password}\n" for user, password in self.passwords)

    def to_json(self) -> str:
        """The file's text."""
        doc = {"version": CREDENTIALS_VERSION, "users": dict(self.passwords)}
        return json.dumps(doc, indent=2) + "\n"


def write_private(path: Path, text: str) -> None:
    """Write `text` to a new file readable by its owner only (0600 from its creation)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_credentials(path: Path, credentials: Credentials) -> None:
    """Write a credentials file (mode 0600)."""
    write_private(path, credentials.to_json())


def read_credentials(path: Path) -> Credentials:
    """Read a credentials file; refuses one that others than its owner may read.

    Raises:
        TransportError: a missing, unreadable, malformed or group/world-readable file.
    """
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TransportError(f"{path}: cannot read credentials ({exc.strerror})") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TransportError(
            f"{path}: mode {stat.S_IMODE(mode):04o}: expected 0600 (chmod 600 {path})"
        )
    try:
        doc = json.loads(text)
    except ValueError:
        raise TransportError(f"{path}: expected a JSON credentials file") from None
    users = doc.get("users") if isinstance(doc, dict) else None
    if (
        doc.get("version") != CREDENTIALS_VERSION
        or not isinstance(users, dict)
        or not all(
            isinstance(k, str) and isinstance(v, str) and v and ":" not in k
            for k, v in users.items()
        )
    ):
        raise TransportError(f"{path}: users: expected a map of user name to password")
    return Credentials(tuple(users.items()))


# --------------------------------------------------------------------------- access control


def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": keys,
    }


def _subject(user: str, tls: bool) -> dict[str, Any]:
    subject: dict[str, Any] = {"id": f"s-{user}", "usernames": [user]}
    if tls:  # both must match: the password and the certificate made for this user
        subject["cert_common_names"] = [user]
    return subject


def access_control(keys: Keys, n: int, tls: bool = False) -> dict[str, Any]:
    """The hub's ``access_control`` section for a run of `n` robots.

    Robot k may put only ``agent/k/*``, hold only the token ``alive/agent/k``, subscribe
    to and receive only ``world/k/*`` and ``control``, watch only the world's token and
    query only ``setup/k``. The observer may subscribe to everything of the run, watch
    every token and query the snapshot; it may put, declare or answer nothing. Anything
    else (and anyone else) is denied: Zenoh drops it at the hub. With `tls`, a subject
    must also present the certificate whose common name is its user name.
    """
    root = keys.root
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for k in range(n):
        own = f"{root}/world/{k}/*"
        mine = [
            _rule(f"r{k}-put", ["put"], "ingress", [f"{root}/agent/{k}/*"]),
            _rule(f"r{k}-token", ["liveliness_token"], "ingress", [keys.agent_alive(k)]),
            _rule(f"r{k}-sub", ["declare_subscriber"], "ingress", [own, keys.control]),
            _rule(f"r{k}-recv", ["put"], "egress", [own, keys.control]),
            _rule(f"r{k}-watch", ["declare_liveliness_subscriber"], "ingress", [keys.world_alive]),
            _rule(f"r{k}-seen", ["liveliness_token"], "egress", [keys.world_alive]),
            _rule(f"r{k}-ask", ["query"], "ingress", [keys.setup(k)]),
            _rule(f"r{k}-told", ["reply"], "egress", [keys.setup(k)]),
            # The world's subscriptions to every robot's keys: a declared publisher sends
            # only where Zenoh knows a subscriber (this tells the robot nothing secret).
            _rule(f"r{k}-route", ["declare_subscriber"], "egress", [f"{root}/agent/*/*"]),
        ]
        rules += mine
        subjects.append(_subject(robot_user(k), tls))
        policies.append({"rules": [r["id"] for r in mine], "subjects": [f"s-{robot_user(k)}"]})
    everything = f"{root}/**"
    watcher = [
        _rule("o-sub", ["declare_subscriber"], "ingress", [everything]),
        _rule("o-recv", ["put"], "egress", [everything]),
        _rule("o-watch", ["declare_liveliness_subscriber"], "ingress", [f"{root}/alive/**"]),
        _rule("o-seen", ["liveliness_token"], "egress", [f"{root}/alive/**"]),
        _rule("o-ask", ["query"], "ingress", [keys.snapshot]),
        _rule("o-told", ["reply"], "egress", [keys.snapshot]),
    ]
    rules += watcher
    subjects.append(_subject(OBSERVER_USER, tls))
    policies.append({"rules": [r["id"] for r in watcher], "subjects": ["s-observer"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def rate_limits(keys: Keys, max_hz: float) -> list[dict[str, Any]]:
    """The hub's ``downsampling``: at most `max_hz` puts a second from each client.

    Zenoh keeps one downsampler per client session (transport) and rule, and drops, in
    the hub before any of the world's code runs, a put on a robot's keys that comes less
    than 1 / `max_hz` seconds after the last one it let through.
    """
    return [
        {
            "id": "robot-rate",
            "flows": ["ingress"],
            "messages": ["put"],
            "rules": [{"key_expr": f"{keys.root}/agent/*/*", "freq": max_hz}],
        }
    ]
