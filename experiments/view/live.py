"""Live: a launched run watched over Zenoh as a read-only observer.

The observer is a plain client of the run's world (the hub named in `launch.json`): it
subscribes to every robot's broadcast (the rectangle law's stage, N, ξ, K, ψ, φ, ...; the
fields of another law's schema, decoded by the law found as the launch found it), watches the
liveliness tokens (who is up, when the world goes), asks the world's snapshot queryable
for the true positions and the message counters ten times a second, and, for runs
small enough, subscribes to the world's deliveries to know whom each robot last heard.
It publishes nothing.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import os
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np

from zenform.agents.lawapi import LawError
from zenform.agents.lawload import find_law
from zenform.agents.lawwire import LawWire
from zenform.agents.wire import STATE
from zenform.experiments.errors import ExperimentError
from zenform.experiments.run.laws import RECTANGLE, is_lattice
from zenform.experiments.run.summary import Summary
from zenform.experiments.view.frames import (
    FLAG_ANCHOR,
    FLAG_CALM,
    FLAG_DESCENDING,
    LATTICE_EVERY_FRAME_MAX_N,
    STATUS_DOWN,
    STATUS_FAILSAFE,
    STATUS_PARTITIONED,
    STATUS_PAUSED,
    Frame,
    finite_or_none,
    lattice_sites,
)
from zenform.experiments.view.runinfo import (
    nemesis_actions,
    outages_of,
    read_config,
    read_summary,
    run_info,
    summary_written,
)
from zenform.transport import codec
from zenform.transport.bridge import Bridge, open_bridge
from zenform.transport.errors import TransportError
from zenform.transport.keys import Keys, robot_of
from zenform.transport.session import client

SNAPSHOT_PERIOD_S = 0.1  # wall s between questions to the world's snapshot queryable
SNAPSHOT_TIMEOUT_S = 1.0
CONNECT_TIMEOUT_S = 10.0
SUMMARY_WAIT_S = 10.0  # wall s to wait for summary.json once the world left
HEARD_MAX_N = 200  # above this the observer does not take every delivery batch
RATE_WINDOW_S = 1.0  # wall s over which messages/s are counted
_RATED = ("delivered", "dropped", "rejected")  # the snapshot's counters shown per second
_ACTION_CHANGE = {"kill": "down", "restart": "up", "pause": "pause", "resume": "resume"}


@contextlib.asynccontextmanager
async def connect_observer(
    endpoint: str, timeout: float = CONNECT_TIMEOUT_S, credentials: Path | None = None
) -> AsyncIterator[Bridge]:
    """The viewer's Zenoh session to a run's world: the one place it is set up.

    Args:
        endpoint: the world's endpoint, e.g. ``tcp/127.0.0.1:7447``.
        timeout: seconds to keep trying to reach it.
        credentials: the run's credentials file (its read-only observer's login is
            used), or None for a run launched `--insecure`.

    Raises:
        ExperimentError: the credentials cannot be read, or the world cannot be reached.
    """
    from zenform.experiments.run.fleet import Access
    from zenform.transport.security import OBSERVER_USER

    security = Access(credentials).client(OBSERVER_USER)
    try:
        async with open_bridge(client(endpoint, timeout=timeout, security=security)) as bridge:
            yield bridge
    except TransportError as exc:
        raise ExperimentError(f"cannot watch the run at {endpoint}: {exc}") from exc


def rates(
    history: collections.deque[tuple[float, tuple[int, ...]]], now: float, counts: tuple[int, ...]
) -> dict[str, float]:
    """Per-second rates of cumulative `counts` over the last `RATE_WINDOW_S` or more.

    `history` holds earlier (time, counts) samples; this one is added, and samples older
    than needed are dropped. Empty until a sample a full window old exists.
    """
    history.append((now, counts))
    while len(history) > 2 and now - history[1][0] >= RATE_WINDOW_S:
        history.popleft()
    then, before = history[0]
    if now - then < RATE_WINDOW_S:
        return {}
    return {
        f"{name}_per_s": (c - b) / (now - then)
        for name, c, b in zip(_RATED, counts, before, strict=True)
    }


def ended_message(summary: Summary | None) -> str:
    """How a run ended, from its summary.json (None: one this zenform cannot read)."""
    if summary is None:
        return "the run ended"
    return f"the run ended: {summary.stop_reason}, {'formed' if summary.formed else 'not formed'}"


class LiveRun:
    """What an observer knows of a launched run now.

    Args:
        run_dir: the run directory of a `zenform launch` still going.

    Raises:
        ExperimentError: the directory has no readable `launch.json` or config.
    """

    def __init__(self, run_dir: Path) -> None:
        from zenform.experiments.run.launch import (
            LAUNCH_NAME,  # matplotlib & co: loaded for --live only
        )

        self.run_dir = run_dir
        try:
            where = json.loads((run_dir / LAUNCH_NAME).read_text(encoding="utf-8"))
            self.run, self.endpoint = str(where["run"]), str(where["endpoint"])
            self.law_path = where.get("law_path")  # a law of the user's own: found there
            secret = where.get("credentials")  # a path; absent for an --insecure run
            self.credentials = None if secret is None else Path(str(secret))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ExperimentError(
                f"{run_dir}: no readable {LAUNCH_NAME}: not a launched run ({exc})"
            ) from exc
        if summary_written(run_dir):  # written at the end of a launch, removed at its start
            raise ExperimentError(
                f"{run_dir}: the run has ended (summary.json is written): "
                f"replay it with `zenform view {run_dir}`"
            )
        self.config = read_config(run_dir)
        n = self.config.get("swarm", {}).get("n")
        if not isinstance(n, int) or n < 1:
            raise ExperimentError(f"{run_dir}: its config.toml names no swarm.n")
        self.n = n
        self.law = str(self.config.get("agent", {}).get("law", RECTANGLE))
        self.rectangle = is_lattice(self.law)
        self.codec, self.fields, unread = self._wire()
        self.keys = Keys(self.run)
        self.schedule = outages_of(self.config)
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        self.have_positions = False
        self.lattice: np.ndarray | None = None
        self.variables: dict[str, np.ndarray] = {
            "stage": np.ones(n, dtype=np.uint8),
            "N": np.zeros(n, dtype=np.uint16),
            "xi": np.ones(n, dtype=np.uint16),
            "K": np.ones(n, dtype=np.uint16),
            "psi": np.zeros(n, dtype=np.float32),
            "phi": np.zeros(n, dtype=np.float32),
            "flags": np.zeros(n, dtype=np.uint8),
        }
        self.reported = np.zeros(n, dtype=bool)  # robots heard from at least once
        self.failsafe = np.zeros(n, dtype=bool)
        self.latest: dict[int, codec.StateMsg] = {}
        self.heard: dict[int, tuple[float, list[int]]] = {}
        self.alive: set[int] = set()
        self.world_up = False
        self.t = 0.0
        self.k = 0
        self._history: collections.deque[tuple[float, tuple[int, ...]]] = collections.deque()
        self.counters: dict[str, Any] = {}
        self.version = 0
        self.state = "connecting"  # connecting, live, ended, error
        self.message: str | None = unread

    def _wire(self) -> tuple[codec.StateCodec | None, tuple[str, ...], str | None]:
        """How its robots' broadcasts decode: the rectangle's codec, or the law's own.

        Another law is found as the launch found it (where Python finds it, or in the
        directory the launch names, or the working one); if it cannot be, the view shows
        the positions, no variables, and says why (the third value).
        """
        if self.rectangle:
            return STATE, (), None
        search = [str(p) for p in (self.law_path, os.getcwd()) if p]
        try:
            law = find_law(self.law, search)
        except LawError as exc:
            return None, (), f"{self.law}: {exc}: the robots' variables are not shown"
        return LawWire(law).codec, law.schema.names, None

    def info(self) -> dict[str, Any]:
        """The page's first message."""
        return {**run_info(self.run_dir, None, "live"), "run": self.run, "endpoint": self.endpoint}

    def status(self) -> dict[str, Any]:
        """The connection's state for the page."""
        return {"type": "status", "state": self.state, "message": self.message}

    # ------------------------------------------------------------------ Zenoh side

    async def watch(self, stop: asyncio.Event) -> None:
        """Follow the run until it ends or `stop` is set; never raises (says why instead)."""
        try:
            async with connect_observer(self.endpoint, credentials=self.credentials) as bridge:
                self._declare(bridge)
                self.state = "live"
                self.version += 1
                while not stop.is_set() and self.state == "live":
                    replies = await bridge.query(self.keys.snapshot, SNAPSHOT_TIMEOUT_S)
                    if replies:
                        with contextlib.suppress(codec.Rejected):
                            self._take_snapshot(
                                codec.decode_map(replies[0], codec.MAX_DELIVERY_BYTES)
                            )
                    self._check_end()
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), SNAPSHOT_PERIOD_S)
        except ExperimentError as exc:
            self.state, self.message = "error", str(exc)
        self.version += 1
        # The world leaves a moment before its summary is written: say how the run ended.
        deadline = time.monotonic() + SUMMARY_WAIT_S
        while self.state == "ended" and not stop.is_set() and time.monotonic() < deadline:
            if summary_written(self.run_dir):
                self.message = ended_message(read_summary(self.run_dir))
                self.version += 1
                return
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), SNAPSHOT_PERIOD_S)

    def _declare(self, bridge: Bridge) -> None:
        keys = self.keys
        bridge.subscribe(keys.all_broadcasts, self._on_broadcast, codec.MAX_STATE_BYTES)
        bridge.watch_liveliness(keys.all_agents_alive, self._on_token)
        bridge.watch_liveliness(keys.world_alive, self._on_world)
        if self.n <= HEARD_MAX_N:
            bridge.subscribe(keys.all_deliveries, self._on_deliveries, codec.MAX_DELIVERY_BYTES)

    def _on_broadcast(self, key: str, data: bytes) -> None:
        robot = robot_of(key)
        if robot is None or robot >= self.n:
            return
        if self.codec is None:
            return
        try:
            msg = self.codec.decode(data, robot, self.n)
        except codec.Rejected:
            return
        self.failsafe[robot] = msg.failsafe
        self.reported[robot] = True
        self.latest[robot] = msg
        if not self.rectangle:  # another law's variables: shown for a robot clicked
            return
        K, psi, phi, xi, N, stage, calm, anchor, descending = msg.shared[:9]
        v = self.variables
        v["K"][robot], v["psi"][robot], v["phi"][robot] = K, psi, phi
        v["xi"][robot], v["N"][robot], v["stage"][robot] = xi, N, stage
        v["flags"][robot] = calm * FLAG_CALM + anchor * FLAG_ANCHOR + descending * FLAG_DESCENDING

    def _on_deliveries(self, key: str, data: bytes) -> None:
        robot = robot_of(key)
        if robot is None or robot >= self.n:
            return
        with contextlib.suppress(codec.Rejected):
            batch = codec.decode_delivery(data, robot, self.n)
            self.heard[robot] = (batch.t, sorted({sender for sender, _ in batch.messages}))

    def _on_token(self, key: str, up: bool) -> None:
        robot = robot_of(key)
        if robot is None:
            return
        if up:
            self.alive.add(robot)
        else:
            self.alive.discard(robot)
        self.version += 1

    def _on_world(self, _key: str, up: bool) -> None:
        if up:
            self.world_up = True
        elif self.world_up:
            self._end("the run ended: the world left")

    def _take_snapshot(self, snap: dict[str, Any]) -> None:
        positions = np.asarray(snap.get("positions", ()), dtype=np.float64)
        if positions.shape == (self.n, 2):
            self.x, self.y = positions[:, 0].copy(), positions[:, 1].copy()
            self.have_positions = True
            if self.rectangle and self.n <= LATTICE_EVERY_FRAME_MAX_N:
                params = self.config.get("params", {})
                K = self.variables["K"] if self.reported.all() else None
                self.lattice = lattice_sites(self.x, self.y, K, params.get("s1"), params.get("s2"))
        self.t = float(snap.get("t", self.t))
        self.k = int(snap.get("k", self.k))
        counts = tuple(int(snap.get(name, 0)) for name in _RATED)
        self.counters.update(rates(self._history, time.monotonic(), counts))
        self.counters.update({
            "stage1": snap.get("stage1"),
            "stage2": snap.get("stage2"),
            "delivered": counts[0],
            "dropped": counts[1],
            "rejected": counts[2],
            "sent": snap.get("sent", 0),
            "error": finite_or_none(snap.get("error")),
            "formed": bool(snap.get("formed")),
            "alive": snap.get("alive"),
        })  # fmt: skip
        self.version += 1

    def _check_end(self) -> None:
        if summary_written(self.run_dir):
            self._end(ended_message(read_summary(self.run_dir)))

    def _end(self, why: str) -> None:
        if self.state == "live":
            self.state, self.message = "ended", why
            self.version += 1

    # ------------------------------------------------------------------ what it shows

    def frame(self) -> Frame | None:
        """The run as the observer knows it now, or None before the first snapshot."""
        if not self.have_positions:
            return None
        status = np.zeros(self.n, dtype=np.uint8)
        if self.alive or self.state != "connecting":
            for robot in range(self.n):
                if robot not in self.alive and self.state == "live":
                    status[robot] |= STATUS_DOWN
        for action in nemesis_actions(self.run_dir):
            robot, change = action["robot"], _ACTION_CHANGE.get(action["action"])
            if not 0 <= robot < self.n:
                continue
            if change == "pause":
                status[robot] |= STATUS_PAUSED
            elif change == "resume":
                status[robot] &= ~np.uint8(STATUS_PAUSED)
        for outage in self.schedule:
            if outage.kind == "partition" and outage.at <= self.t < (outage.until or np.inf):
                for robot in outage.robots:
                    if 0 <= robot < self.n:
                        status[robot] |= STATUS_PARTITIONED
        status[self.failsafe] |= STATUS_FAILSAFE
        counters = {**self.counters, "down": int(np.count_nonzero(status & STATUS_DOWN))}
        return Frame(
            t=self.t,
            k=self.k,
            x=self.x,
            y=self.y,
            variables=self.variables if self.rectangle and self.reported.any() else {},
            status=status,
            lattice=self.lattice,
            counters=counters,
        )

    def events(self) -> list[list[Any]]:
        """What the nemesis did so far: [t, robot, change] (nemesis.jsonl)."""
        return [
            [a["t"], a["robot"], _ACTION_CHANGE.get(a["action"], a["action"])]
            for a in nemesis_actions(self.run_dir)
        ]

    def robot(self, robot: int) -> dict[str, Any] | None:
        """Robot `robot`'s last broadcast and whom it last heard, or None."""
        msg = self.latest.get(robot)
        if msg is None:
            return None
        heard_t, heard = self.heard.get(robot, (None, []))
        out: dict[str, Any] = {"type": "robot", "id": robot, "t": msg.t, "x": msg.x, "y": msg.y}
        if self.rectangle:
            names = ("K", "psi", "phi", "xi", "N", "stage", "calm", "anchor", "descending")
            out.update(zip(names, msg.shared[:9], strict=True))
        else:  # the law's own broadcast, field by field (its schema's names)
            out["law"] = {name: value for name, value in zip(self.fields, msg.shared, strict=True)}
        return {
            **out,
            "late": msg.late,
            "failsafe": msg.failsafe,
            "heard_t": heard_t,
            "heard": heard if self.n <= HEARD_MAX_N else None,
            "missed": None,
        }
