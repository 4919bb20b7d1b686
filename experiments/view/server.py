"""The view's web server: the page, its static files, and one WebSocket per browser.

Replay: the page asks for the frame at a time (one request in flight, so it never gets
more frames than it draws: that is the decimation) and gets a binary frame
(`experiments.view.frames`); the server follows a log still being written and tells
every page when the timeline grows. Live: the server pushes the newest frame to each
page at most `LIVE_FRAME_PERIOD_S` apart, skipping what a slow page could not take.
A page that goes away, or sends nonsense, costs only its own connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from pathlib import Path
from typing import Any

import msgpack
from aiohttp import WSMsgType, web

from zenform.experiments.errors import ExperimentError
from zenform.experiments.view.frames import DeltaEncoder
from zenform.experiments.view.live import LiveRun
from zenform.experiments.view.replay import Event, RunLog
from zenform.experiments.view.runinfo import (
    nemesis_actions,
    outages_of,
    read_config,
    run_info,
    summary_written,
)
from zenform.world.runlog import LOG_NAME

STATIC_DIR = Path(__file__).parent / "static"
HOST = "127.0.0.1"
LOG_POLL_S = 0.5  # wall s between looks at a log still being written
LIVE_FRAME_PERIOD_S = 0.1  # wall s between frames pushed to a live page
MAX_CLIENT_MESSAGE_BYTES = 4096
_ACTION_CHANGE = {"kill": "down", "restart": "up", "pause": "pause", "resume": "resume"}


class Replay:
    """A run directory replayed from its log (and followed while it grows).

    Raises:
        ExperimentError: the directory or its log is missing or unreadable.
    """

    def __init__(self, run_dir: Path) -> None:
        if not run_dir.is_dir():
            raise ExperimentError(f"{run_dir}: no such run directory")
        path = run_dir / LOG_NAME
        try:
            self.log = RunLog(path)
        except OSError as exc:
            raise ExperimentError(f"{run_dir}: no readable {LOG_NAME} ({exc.strerror})") from exc
        self.run_dir = run_dir
        self.log.poll()
        self.schedule = outages_of(read_config(run_dir))
        self.actions: list[Event] = []
        self._read_actions()

    def _read_actions(self) -> None:
        """The launcher's nemesis actions (a launched run's log has none of its own)."""
        self.actions = [
            Event(a["t"], a["robot"], _ACTION_CHANGE[a["action"]])
            for a in nemesis_actions(self.run_dir)
            if a["action"] in _ACTION_CHANGE
        ]

    def info(self) -> dict[str, Any]:
        """The page's first message."""
        return run_info(self.run_dir, self.log.head, "replay")

    def timeline(self) -> dict[str, Any]:
        """Span, metric series, events and state of the log, for the page."""
        writer_done = summary_written(self.run_dir)
        out = self.log.timeline(torn_tail=writer_done and self.log.bytes_pending > 0)
        out["events"] += [[e.t, e.robot, e.change] for e in self.actions]
        if out["state"] == "growing" and writer_done:
            out["state"] = "no end record"  # the writer died before its last record
        return out

    async def follow(self, stop: asyncio.Event) -> None:
        """Read what the writer appends, until `stop`."""
        while not stop.is_set():
            if self.log.poll():
                self._read_actions()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), LOG_POLL_S)

    def close(self) -> None:
        """Close the log."""
        self.log.close()


class ViewServer:
    """Serves one run (a `Replay` or a `LiveRun`) to any number of pages."""

    def __init__(self, source: Replay | LiveRun) -> None:
        self.source = source
        self.stop = asyncio.Event()
        self.pages: set[web.WebSocketResponse] = set()
        self.app = web.Application()
        self.app.router.add_get("/", self._index)
        self.app.router.add_get("/ws", self._websocket)
        self.app.router.add_static("/static/", STATIC_DIR)

    async def _index(self, _request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_CLIENT_MESSAGE_BYTES)
        await ws.prepare(request)
        self.pages.add(ws)
        encoder = DeltaEncoder()
        pusher = asyncio.create_task(self._push(ws, encoder))
        try:
            await ws.send_json(self.source.info())
            async for message in ws:
                if message.type != WSMsgType.TEXT:
                    continue
                try:
                    request_ = json.loads(message.data)
                    if not isinstance(request_, dict):
                        raise ValueError("not an object")
                except ValueError as exc:
                    await ws.send_json({"type": "error", "message": f"bad request: {exc}"})
                    continue
                try:
                    await self._answer(ws, encoder, request_)
                except (OSError, ValueError, KeyError, TypeError, msgpack.UnpackException) as exc:
                    # a bug or a log that changed under us: this request fails, not the page
                    print(f"zenform view: {request_}: {exc!r}", file=sys.stderr)
                    await ws.send_json({"type": "error", "message": f"{type(exc).__name__}: {exc}"})
        except ConnectionResetError:
            pass  # the page went away: nothing to tell anyone
        finally:
            pusher.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionResetError):
                await pusher
            self.pages.discard(ws)
        return ws

    async def _answer(
        self, ws: web.WebSocketResponse, encoder: DeltaEncoder, request: dict[str, Any]
    ) -> None:
        kind = request.get("type")
        source = self.source
        if kind == "frame" and isinstance(source, Replay):
            t = request.get("t")
            if not isinstance(t, int | float):
                await ws.send_json({"type": "error", "message": "frame: t must be a number"})
                return
            frame = source.log.frame(float(t), source.schedule, source.actions)
            if frame is not None and request.get("lattice"):
                frame = await source.log.with_lattice(frame)
            if frame is None:
                await ws.send_json({"type": "empty", "message": "the log has no positions yet"})
                return
            await ws.send_bytes(encoder.encode(frame, {"asked": t}))
        elif kind == "robot":
            robot = request.get("id")
            if not isinstance(robot, int):
                await ws.send_json({"type": "error", "message": "robot: id must be an integer"})
                return
            if isinstance(source, Replay):
                t = request.get("t")
                info = source.log.robot(float(t) if isinstance(t, int | float) else 0.0, robot)
            else:
                info = source.robot(robot)
            await ws.send_json(info or {"type": "robot", "id": robot, "unknown": True})
        else:
            await ws.send_json({"type": "error", "message": f"unknown request {kind!r}"})

    async def _push(self, ws: web.WebSocketResponse, encoder: DeltaEncoder) -> None:
        """What the page is told without asking: timeline growth, or live frames."""
        source = self.source
        seen = -1
        while not ws.closed:
            if isinstance(source, Replay):
                if source.log.version != seen or seen == -1:
                    seen = source.log.version
                    await ws.send_json(source.timeline())
                await asyncio.sleep(LOG_POLL_S)
                continue
            if source.version != seen:
                seen = source.version
                await ws.send_json({**source.status(), "events": source.events()})
                frame = source.frame()
                if frame is not None:
                    await ws.send_bytes(encoder.encode(frame))
            await asyncio.sleep(LIVE_FRAME_PERIOD_S)


async def serve(source: Replay | LiveRun, port: int, announce: bool = True) -> None:
    """Serve `source` on 127.0.0.1:`port` (0: a free port) until SIGINT or SIGTERM.

    Raises:
        ExperimentError: the port cannot be listened on.
    """
    server = ViewServer(source)
    runner = web.AppRunner(server.app, handle_signals=False, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, HOST, port)
    try:
        await site.start()
    except OSError as exc:
        await runner.cleanup()
        raise ExperimentError(
            f"--port {port}: cannot listen on {HOST}:{port}: {exc.strerror}"
        ) from exc
    bound = runner.addresses[0][1]
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, server.stop.set)
    if isinstance(source, Replay):
        background = asyncio.create_task(source.follow(server.stop))
        what = f"replay of {source.run_dir}"
    else:
        background = asyncio.create_task(source.watch(server.stop))
        what = f"live view of {source.run} ({source.endpoint})"
    if announce:
        print(f"zenform view: http://{HOST}:{bound}/  {what}  (Ctrl-C to stop)", flush=True)
    try:
        await server.stop.wait()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        for ws in list(server.pages):
            with contextlib.suppress(ConnectionResetError):
                await ws.close()
        await runner.cleanup()
        await background
        if isinstance(source, Replay):
            source.close()


def view_command(run_dir: Path, live: bool, port: int) -> int:
    """`zenform view`: serve a run directory's replay, or its live run, until Ctrl-C."""
    if not 0 <= port <= 65535:
        raise ExperimentError(f"--port {port}: expected 0..65535")
    source: Replay | LiveRun = LiveRun(run_dir) if live else Replay(run_dir)
    asyncio.run(serve(source, port))
    print("zenform view: stopped", file=sys.stderr)
    return 0
