"""What the hub refused, counted from Zenoh's own log.

Zenoh drops a denied message, or refuses a session with bad credentials, without
telling the application: it only logs it (a refused login at DEBUG, an access-control
decision at TRACE, on stdout). `RefusalTap` raises just those two log targets, routes
the process's stdout through a pipe, and a thread counts the refusals in the lines that
go by and passes every other line on. What it counts (docs/security.md):

- ``sessions``: sessions refused at the handshake, by reason (``invalid_password``,
  ``no_credentials``, ``unknown_user``, ``other``);
- ``denied``: messages and declarations access control dropped, by user name and by
  kind (``put (ingress)``, ``declare subscriber (ingress)``, ...).

It depends on the wording of Zenoh 1.x's log lines; a line it does not recognise is
not counted, so the counts are a lower bound.
"""

from __future__ import annotations

import collections
import contextlib
import os
import re
import sys
import threading
from typing import Any

import zenoh

ACCEPT_TARGET = "zenoh_transport::unicast::establishment::accept"
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
INTERCEPTOR_TARGET = "zenoh::net::routing::interceptor"  # logs "Msg intercepted!" on a drop
JOIN_TIMEOUT = 2.0  # s to wait for the counting thread to read the last lines
INTERCEPTED = "Msg intercepted!"
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_INTERCEPTOR = INTERCEPTOR_TARGET.encode()
_ACCEPT = ACCEPT_TARGET.encode()
CHUNK_BYTES = 1 << 16
LEVEL_WITHIN = 64  # bytes: a log line's level comes after its timestamp, within these
_DECISION = re.compile(
    r"Username\(([^)]*)\).* is unauthorized to (.+?) \((ingress|egress)\) on (\S+)"
)
MESSAGE_KINDS = ("put", "delete", "query", "reply")  # the rest are declarations
_SESSION_REASONS = (
    ("Invalid password", "invalid_password"),
    ("Expected extension", "no_credentials"),
    ("Invalid user.", "unknown_user"),
)


class RefusalTap:
    """Counts the hub's refusals from Zenoh's log; `start` before the session opens."""

    def __init__(self) -> None:
        self.sessions: collections.Counter[str] = collections.Counter()
        self.denied_by_user: collections.Counter[str] = collections.Counter()  # messages
        self.denied_by_kind: collections.Counter[str] = collections.Counter()
        self.declarations: collections.Counter[str] = collections.Counter()
        self.rate_limited = 0  # puts the hub's downsampling dropped
        self._lock = threading.Lock()
        self._last: dict[bytes, str] = {}  # per Zenoh thread: its last unauthorized decision
        self._thread: threading.Thread | None = None
        self._saved_stdout = -1

    def start(self) -> None:
        """Route stdout through the counter and turn on the two log targets."""
        base = os.environ.get("RUST_LOG", "error")
        os.environ["RUST_LOG"] = f"{base},{ACCEPT_TARGET}=debug,{INTERCEPTOR_TARGET}=trace"
        sys.stdout.flush()
        self._saved_stdout = os.dup(1)
        read, write = os.pipe()
        os.dup2(write, 1)
        os.close(write)
        self._thread = threading.Thread(target=self._pump, args=(read,), daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or("error")

    def stop(self) -> None:
        """Give stdout back and count the last lines (after the session closed)."""
        if self._thread is None:
            return
        sys.stdout.flush()
        os.dup2(self._saved_stdout, 1)  # closes the pipe's last writer: the thread sees EOF
        self._thread.join(JOIN_TIMEOUT)
        os.close(self._saved_stdout)
        self._thread = None

    def counts(self) -> dict[str, Any]:
        """The refusals so far.

        ``sessions``: refused handshakes by reason; ``denied``: messages (put, delete,
        query, reply) dropped, in all, by user and by kind; ``declarations_denied``:
        declarations (subscribers, queryables, tokens) not accepted or not passed on,
        by kind. A client's declarations are passed to every other client, so a robot
        is refused, harmlessly, the sight of another's subscriptions: counted there.
        """
        with self._lock:
            return {
                "sessions": dict(sorted(self.sessions.items())),
                "denied": sum(self.denied_by_kind.values()),
                "denied_by_user": dict(sorted(self.denied_by_user.items())),
                "denied_by_kind": dict(sorted(self.denied_by_kind.items())),
                "declarations_denied": dict(sorted(self.declarations.items())),
                "rate_limited": self.rate_limited,
            }

    def _pump(self, fd: int) -> None:
        out = self._saved_stdout
        rest = b""
        while chunk := os.read(fd, CHUNK_BYTES):  # whole chunks: a flood logs many lines
            *lines, rest = (rest + chunk).split(b"\n")
            passed = [raw for raw in lines if not self._swallowed(raw)]
            if passed:
                with contextlib.suppress(OSError):  # the terminal went away
                    os.write(out, b"\n".join(passed) + b"\n")
        if rest and not self._swallowed(rest):
            with contextlib.suppress(OSError):
                os.write(out, rest)
        os.close(fd)

    def _swallowed(self, raw: bytes) -> bool:
        """Count `raw` if it is one of ours; whether it stays off the terminal."""
        if _INTERCEPTOR not in raw and _ACCEPT not in raw:
            return False
        head = raw[:LEVEL_WITHIN]
        loud = b"WARN" in head or b"ERROR" in head
        if b" is authorized to " in raw:  # by far the most frequent: keep it cheap
            self._last.pop(_thread(raw), None)
        else:
            self._count(_ANSI.sub(b"", raw).decode(errors="replace"))
        return not loud  # our own raised levels are not for the terminal

    def _count(self, line: str) -> None:
        tid = _thread(line.encode())
        with self._lock:
            if ACCEPT_TARGET in line:
                for text, reason in _SESSION_REASONS:
                    if text in line:
                        self.sessions[reason] += 1
                        return
                if "UsrPwd extension" in line:
                    self.sessions["other"] += 1
                return
            if INTERCEPTED in line:
                decision = self._last.pop(tid, None)
                if decision is None:  # no access-control refusal: the downsampler's drop
                    self.rate_limited += 1
                    return
                m = _DECISION.search(decision)
                if m is not None:
                    kind = f"{m[2].lower()} ({m[3]})"
                    if kind.split()[0] in MESSAGE_KINDS:
                        self.denied_by_user[m[1]] += 1
                        self.denied_by_kind[kind] += 1
                    else:
                        self.declarations[kind] += 1
                return
            if " is unauthorized to " in line:
                self._last[tid] = line


def _thread(raw: bytes) -> bytes:
    """The Zenoh thread id in a log line (decisions and drops pair up per thread)."""
    at = raw.find(b"ThreadId(")
    return raw[at : raw.find(b")", at)] if at >= 0 else b""
