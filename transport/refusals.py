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
import fcntl
import os
import re
import sys
import threading
import time
from typing import Any

import zenoh

ACCEPT_TARGET = "zenoh_transport::unicast::establishment::accept"
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
INTERCEPTOR_TARGET = "zenoh::net::routing::interceptor"  # logs "Msg intercepted!" on a drop
# The downsampler also logs each drop, with the message formatted: twice the lines and
# the costlier one. "Msg intercepted!" alone counts the drop, so that target stays quiet.
DOWNSAMPLING_TARGET = "zenoh::net::routing::interceptor::downsampling"
JOIN_TIMEOUT = 2.0  # s to wait for the counting thread to read the last lines
INTERCEPTED = "Msg intercepted!"
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_INTERCEPTOR = INTERCEPTOR_TARGET.encode()
_ACCEPT = ACCEPT_TARGET.encode()
_INTERCEPTED = INTERCEPTED.encode()
_UNAUTHORIZED = b" is unauthorized to "
CHUNK_BYTES = 1 << 20
PIPE_BYTES = 1 << 20  # the pipe's buffer (Linux's default cap): room for a flood's lines
PUMP_PAUSE = 0.02  # s between reads: a flood's lines are then read in a few large chunks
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
        os.environ["RUST_LOG"] = (
            f"{base},{ACCEPT_TARGET}=debug,{INTERCEPTOR_TARGET}=trace,{DOWNSAMPLING_TARGET}=info"
        )
        sys.stdout.flush()
        self._saved_stdout = os.dup(1)
        read, write = os.pipe()
        pause = 0.0
        with contextlib.suppress(OSError):  # not Linux, or over the system's cap
            fcntl.fcntl(write, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
            # Zenoh's threads write one line a message; read back at once, a line a
            # read, they cost the world more than the messages did. A 1 MB pipe holds
            # far more than a pause's worth, so a writer never waits on it.
            pause = PUMP_PAUSE
        os.dup2(write, 1)
        os.close(write)
        self._thread = threading.Thread(target=self._pump, args=(read, pause), daemon=True)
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

    def _pump(self, fd: int, pause: float) -> None:
        out = self._saved_stdout
        rest = b""
        while chunk := os.read(fd, CHUNK_BYTES):  # whole chunks: a flood logs many lines
            if pause and len(chunk) < CHUNK_BYTES:
                time.sleep(pause)  # let the next lines gather (see `start`)
            data = rest + chunk
            cut = data.rfind(b"\n") + 1
            body, rest = data[:cut], data[cut:]
            if self._only_drops(body):
                continue
            lines = body.split(b"\n")[:-1]
            passed = [raw for raw in lines if not self._swallowed(raw)]
            if passed:
                with contextlib.suppress(OSError):  # the terminal went away
                    os.write(out, b"\n".join(passed) + b"\n")
        if rest and not self._swallowed(rest):
            with contextlib.suppress(OSError):
                os.write(out, rest)
        os.close(fd)

    def _only_drops(self, body: bytes) -> bool:
        """Count `body` at once if it is only access-control lines and rate-limit drops.

        Under a flood nearly every line is the downsampler's "Msg intercepted!" (or an
        allowed decision): counted without splitting the chunk into lines, the world's
        time goes to the run. Anything else (a refusal, a handshake, a warning, a line
        not ours, a line of a thread whose last refusal has not met its drop yet) takes
        the line-by-line way.
        """
        if (
            any(tid in body for tid in self._last)  # a decision waits for its drop there
            or _UNAUTHORIZED in body
            or _ACCEPT in body
            or body.count(_INTERCEPTOR) != body.count(b"\n")
            or b"WARN" in body
            or b"ERROR" in body
        ):
            return False
        self.rate_limited += body.count(_INTERCEPTED)
        return True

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
