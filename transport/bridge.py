"""The asyncio bridge: Zenoh's threads hand bytes to one event loop, and nothing else.

A Zenoh callback only copies the payload, appends a ready-to-run item to a queue and,
when the queue was empty, wakes the loop with ``call_soon_threadsafe``. Decoding, logic
and publishing all run on the loop. A payload over its subscription's size cap is not
even copied, and a full queue drops the newest item: both are counted, so a flood can
neither stall Zenoh's threads nor grow memory without bound.

An `Inbox` is the other way in, for a key the loop reads at times of its own choosing
(a robot's deliveries, read at its sample): Zenoh keeps the samples in a ring of its
own, without running Python or taking the interpreter's lock on its receiving thread,
and the loop takes them all at once; nothing wakes the loop.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import traceback
from collections.abc import AsyncIterator, Callable
from typing import Any

import zenoh

from zenform.transport.codec import RejectCounter
from zenform.transport.errors import TransportError
from zenform.transport.session import Endpoints, open_session

MAX_REPORTED_ERRORS = 10  # handler tracebacks printed to stderr; the rest are counted
FAIR_SHARE = 256  # items run before the pump yields to the loop's other tasks
QUEUE_CAP = 200_000  # items waiting for the loop; beyond this new ones are dropped

OnBytes = Callable[[str, bytes], None]
OnLiveliness = Callable[[str, bool], None]
OnQuery = Callable[[str], bytes | None]


class Publisher:
    """Puts bytes on one key expression."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher

    def put(self, payload: bytes) -> None:
        """Publish one payload (from the loop, never from a Zenoh callback)."""
        self._publisher.put(payload)

    @property
    def matched(self) -> bool:
        """Whether Zenoh knows a subscriber for this key: only then does a put go out."""
        return bool(self._publisher.matching_status)


class Inbox:
    """The payloads that arrived on one key, held in Zenoh until `take` (`Bridge.inbox`).

    The ring holds `capacity` samples; beyond that the oldest go, uncounted (for a
    robot's deliveries, one a period, that is a stall of `capacity` periods).
    """

    def __init__(
        self, subscriber: zenoh.Subscriber[Any], max_bytes: int, rejected: RejectCounter
    ) -> None:
        self._subscriber = subscriber
        self._max_bytes = max_bytes
        self._rejected = rejected

    def take(self, limit: int | None = None) -> list[tuple[str, bytes]]:
        """What arrived since the last take: (key, payload)s, oldest first (on the loop).

        Args:
            limit: take at most this many; the rest wait for the next take.
        """
        taken: list[tuple[str, bytes]] = []
        while (limit is None or len(taken) < limit) and (
            sample := self._subscriber.try_recv()
        ) is not None:
            payload = sample.payload
            if len(payload) > self._max_bytes:
                self._rejected.add("oversize")
                continue
            taken.append((str(sample.key_expr), payload.to_bytes()))
        return taken


class Bridge:
    """An open Zenoh session bridged into the running asyncio loop.

    Create with `open_bridge`. Handlers given to `subscribe`, `watch_liveliness` and
    `answer` run on the loop, one at a time, in arrival order.

    Attributes:
        rejected: messages dropped before decoding (``oversize``, ``overflow``).
    """

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop) -> None:
        self._session = session
        self._loop = loop
        self._queue: collections.deque[Callable[[], None]] = collections.deque()
        self._wake = asyncio.Event()
        self._closed = False
        self._tokens: list[zenoh.LivelinessToken] = []
        self._overflow = 0  # written on Zenoh's threads, read on the loop
        self._oversize = 0
        self.rejected = RejectCounter()
        self.handler_errors = 0

    # ------------------------------------------------------------------ Zenoh's side

    def _hand_over(self, item: Callable[[], None]) -> None:
        """Queue `item` for the loop (runs on a Zenoh thread: must not block)."""
        if self._closed:
            return
        if len(self._queue) >= QUEUE_CAP:
            self._overflow += 1
            return
        self._queue.append(item)
        if len(self._queue) == 1:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                self._loop.call_soon_threadsafe(self._wake.set)

    # ------------------------------------------------------------------ the loop's side

    async def pump(self) -> None:
        """Run queued items on the loop until cancelled (started by `open_bridge`)."""
        queue = self._queue
        while True:
            await self._wake.wait()
            self._wake.clear()
            done = 0
            while queue:
                if done == FAIR_SHARE:  # under a flood, let the loop's other tasks run too
                    done = 0
                    await asyncio.sleep(0)
                    continue
                done += 1
                item = queue.popleft()
                try:
                    item()
                except Exception:  # a bug in one handler must not stop all delivery
                    self.handler_errors += 1
                    if self.handler_errors <= MAX_REPORTED_ERRORS:
                        traceback.print_exc()
            self._collect_drops()

    def _collect_drops(self) -> None:
        overflow, self._overflow = self._overflow, 0
        oversize, self._oversize = self._oversize, 0
        if overflow:
            self.rejected.add("overflow", overflow)
        if oversize:
            self.rejected.add("oversize", oversize)

    def subscribe(self, key: str, handler: OnBytes, max_bytes: int) -> None:
        """Call ``handler(key, payload)`` on the loop for each sample on `key`.

        Args:
            key: a key expression (wildcards allowed).
            handler: runs on the loop with the sample's key and payload bytes.
            max_bytes: larger payloads are dropped uncopied and counted as ``oversize``.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload
            if len(payload) > max_bytes:
                self._oversize += 1
                if len(self._queue) == 0:  # let the loop pick the count up soon
                    self._hand_over(self._collect_drops)
                return
            self._hand_over(functools.partial(handler, str(sample.key_expr), payload.to_bytes()))

        self._session.declare_subscriber(key, on_sample)

    def inbox(self, key: str, max_bytes: int, capacity: int) -> Inbox:
        """Hold the samples on `key` in Zenoh until the loop takes them (`Inbox.take`).

        Args:
            key: a key expression.
            max_bytes: larger payloads are dropped when taken, counted as ``oversize``.
            capacity: samples held at most; the oldest go first.
        """
        ring: zenoh.handlers.RingChannel[zenoh.Sample] = zenoh.handlers.RingChannel(capacity)
        return Inbox(self._session.declare_subscriber(key, ring), max_bytes, self.rejected)

    def watch_liveliness(self, key: str, handler: OnLiveliness) -> None:
        """Call ``handler(token_key, alive)`` on the loop as tokens under `key` come and go.

        Tokens already present are reported first (alive = True).
        """

        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._hand_over(functools.partial(handler, str(sample.key_expr), alive))

        self._session.liveliness().declare_subscriber(key, on_sample, history=True)

    def answer(self, key: str, handler: OnQuery) -> None:
        """Answer queries on `key` with ``handler(query_key)`` run on the loop.

        The handler returns the reply's payload, or None to send no reply.
        """

        def on_query(query: zenoh.Query) -> None:
            self._hand_over(functools.partial(self._reply, query, handler))

        self._session.declare_queryable(key, on_query)

    @staticmethod
    def _reply(query: zenoh.Query, handler: OnQuery) -> None:
        key = str(query.key_expr)
        try:
            payload = handler(key)
            if payload is not None:
                query.reply(key, payload)
        finally:
            query.drop()  # tells the querier this replier is done

    async def query(self, key: str, timeout: float) -> list[bytes]:
        """The payloads of every reply to a query on `key`, within `timeout` seconds."""
        replies: list[bytes] = []
        done = self._loop.create_future()

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                self._hand_over(functools.partial(replies.append, ok.payload.to_bytes()))

        def on_done() -> None:
            def finish() -> None:
                if not done.done():
                    done.set_result(None)

            self._hand_over(finish)

        self._session.get(key, zenoh.handlers.Callback(on_reply, on_done), timeout=timeout)
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(done, timeout + 1.0)
        return replies

    def publisher(self, key: str, *, drop: bool = True) -> Publisher:
        """A publisher on `key`, express (no batching delay).

        Args:
            key: the key expression.
            drop: under congestion drop the message (state streams) rather than wait
                for the network (lockstep and control messages, which must arrive).
        """
        congestion = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        return Publisher(
            self._session.declare_publisher(key, congestion_control=congestion, express=True)
        )

    def put(self, key: str, payload: bytes) -> None:
        """Publish one payload on `key` without a publisher (from the loop).

        Unlike a declared publisher, which sends only once Zenoh knows a subscriber that
        matches, this always sends to the hub (tools, and tests of what the hub refuses).
        """
        self._session.put(key, payload)

    def declare_token(self, key: str) -> None:
        """Announce this process on `key` until the session closes."""
        # A token lives as long as its Python object: keep it until the session closes.
        self._tokens.append(self._session.liveliness().declare_token(key))

    def close(self) -> None:
        """Close the session: every subscriber, queryable, token and publisher goes."""
        self._closed = True
        self._session.close()


@contextlib.asynccontextmanager
async def open_bridge(endpoints: Endpoints) -> AsyncIterator[Bridge]:
    """Open a session and bridge it into the running loop; closed on exit, always.

    Raises:
        TransportError: the session could not be opened.
    """
    zenoh.init_log_from_env_or("error")
    loop = asyncio.get_running_loop()
    # zenoh.open blocks while a client retries its hub: keep the loop free meanwhile.
    session = await asyncio.to_thread(open_session, endpoints)
    bridge = Bridge(session, loop)
    pump = asyncio.create_task(bridge.pump(), name="zenoh-bridge")
    try:
        yield bridge
    finally:
        pump.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await pump
        bridge.close()


__all__ = ["Bridge", "Publisher", "TransportError", "open_bridge"]
