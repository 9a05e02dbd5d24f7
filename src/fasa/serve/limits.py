"""`fasa serve`'s limits on what clients may hold: open connections, handshakes under way, the time one
message may take to arrive, the time a connection may stay silent, and the bytes all connections together
hold unread.

:class:`GuardedConnection` counts, per connection, what websockets holds that the handler has not read
(a frame still arriving, the fragments of a message being assembled, whole messages queued);
:class:`ConnectionLimits` (the server's base) sums it over all connections and closes the largest
holder with 1013 above ``max_buffered_bytes``, closes a connection whose message takes longer than
``assembly_timeout`` with 1008, closes a connection that sent no message for ``idle_timeout`` with 1008,
answers a handshake above ``max_connections`` with 503, and drops the oldest TCP connection still to send
its HTTP request when more than ``max_connections`` of them wait (a handshake flood then holds a bounded
number of file handles).
"""

from __future__ import annotations

import asyncio
import http
import logging
from collections import deque
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.frames import DATA_OPCODES, CloseCode, Frame
from websockets.http11 import Response
from websockets.protocol import CONNECTING, OPEN

logger = logging.getLogger("fasa.serve")

HANDSHAKE_PATIENCE_S = 1.0
"""Seconds a TCP connection may wait to send its HTTP request before it may be dropped to keep at most
``max_connections`` of them (a robot sends it within one round trip)."""

HANDSHAKE_BURST = 4
"""Above this many times ``max_connections`` TCP connections without their HTTP request, the oldest is dropped
at once, however short it waited (a burst of robots connecting together stays below it)."""


ACCEPT_ERROR_EVERY_S = 60.0
"""Seconds between two log lines about accept() failing for want of file handles (asyncio retries every second)."""


class AcceptErrors:
    """An event loop's exception handler that turns asyncio's ERROR with a traceback for every accept() retry when
    the process is out of file handles (EMFILE: once a second) into one line per ACCEPT_ERROR_EVERY_S with a count;
    every other context goes to the handler it replaces."""

    MESSAGE = "socket.accept() out of system resource"

    def __init__(self, previous: Any = None) -> None:
        self.previous = previous
        self.count = 0  # failed accepts since the last line
        self.total = 0
        self._logged_at: float | None = None

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict) -> None:
        handle = context.get("handle")
        callback = getattr(getattr(handle, "_callback", None), "__name__", None)
        if callback == "_start_serving" and isinstance(context.get("exception"), ValueError):
            # asyncio's accept retry, fired after the server closed its socket (fd -1): nothing is lost
            logger.debug("an accept retry after the server closed: %s", context.get("exception"))
            return
        if context.get("message") != self.MESSAGE:
            if self.previous is not None:
                self.previous(loop, context)
            else:
                loop.default_exception_handler(context)
            return
        self.count += 1
        self.total += 1
        now = loop.time()
        if self._logged_at is not None and now - self._logged_at < ACCEPT_ERROR_EVERY_S:
            return
        error = context.get("exception")
        logger.error(
            "cannot accept connections: %s (%d times since the last line; retried every second; lower "
            "--max-connections or raise `ulimit -n`)",
            f"{type(error).__name__}: {error}" if error is not None else "out of file handles",
            self.count,
        )
        self.count, self._logged_at = 0, now


class GuardedConnection(ServerConnection):
    """A connection whose unread bytes the server accounts, so that limits can hold them.

    ``buffered``: bytes of messages received but not read by the handler yet: the fragments of
    one still being assembled, complete ones queued, and a frame still arriving. ``guard`` (the
    :class:`ConnectionLimits`, the server) is set on the subclass each server makes.
    """

    guard: ConnectionLimits

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.partial = 0  # bytes of the message being assembled
        self.complete: deque[int] = deque()  # sizes of whole messages the handler has not read
        self.held = 0  # what the guard counts for this connection now
        self.started: float | None = None  # when the unfinished message began (loop time)
        self.timer: asyncio.TimerHandle | None = None
        self.failed = False
        self.number = 0  # the session number, once the handler runs
        self.last_active = 0.0  # when it last sent a message, or was last answered (loop time)
        self.busy = False  # a request of it is being answered: its silence is the server's, not idleness
        self.idle_timer: asyncio.TimerHandle | None = None

    def _frame_bytes(self) -> int:
        # a frame whose payload is still arriving waits in the protocol's reader (websockets' StreamReader)
        return len(getattr(getattr(self.protocol, "reader", None), "buffer", b""))

    def buffered(self) -> int:
        if self.failed:
            return 0
        return self.partial + sum(self.complete) + self._frame_bytes()

    def process_event(self, event: Any) -> None:
        super().process_event(event)
        if not isinstance(event, Frame):  # the HTTP request: its handshake is no longer waiting for it
            self.guard._handshaking.pop(self, None)
        if isinstance(event, Frame) and event.opcode in DATA_OPCODES:
            # only messages count as activity: pongs answer the server's own pings, which any idle client does
            self.last_active = self.loop.time()
            self.partial += len(event.data)
            if event.fin:
                self.complete.append(self.partial)
                self.partial, self.started = 0, None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        self.guard._connections.add(self)
        self.guard._handshake_started(self)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self.guard._account(self)

    def message_read(self) -> None:
        """The handler took the oldest whole message."""
        if self.complete:
            self.complete.popleft()
        self.guard._account(self)

    def answering(self, busy: bool) -> None:
        """The handler starts (True) or ends (False) answering a request; the idle clock restarts at its end."""
        self.busy = busy
        self.last_active = self.loop.time()

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        self.partial, self.started = 0, None
        self.complete.clear()
        if self.timer is not None:
            self.timer.cancel()
        if self.idle_timer is not None:
            self.idle_timer.cancel()
        self.guard._lost(self)

    def fail(self, code: int, reason: str) -> None:
        """Close with ``code`` now and drop what it buffered (websockets' own way for a protocol error)."""
        if self.failed or self.protocol.state is not OPEN:
            return
        self.failed = True
        self.protocol.fail(code, reason)  # sends the close frame; further input is discarded unread
        self.send_data()
        self.recv_messages.close()  # frees the fragments assembled so far (the handler's read ends)
        self.partial = 0
        self.complete.clear()
        self.loop.call_later(self.close_timeout or 10.0, self._abort)

    def _abort(self) -> None:
        if not self.connection_lost_waiter.done():
            self.transport.abort()


class ConnectionLimits:
    """The limits' state and checks, shared by every connection of one server (its base class).

    ``max_connections``: connections held at most; a handshake above it is answered 503. As many TCP
    connections again may wait to send their HTTP request; one more drops the one waiting longest.
    ``assembly_timeout``: seconds a message may take to arrive whole, else its connection closes with
    1008. ``max_buffered_bytes``: what all connections together may hold of messages not read yet;
    above it the connection holding the most closes with 1013 (try again later). ``idle_timeout``:
    seconds an open connection may send no message (a request being answered does not count), else it
    closes with 1008.
    """

    def __init__(
        self, max_connections: int, assembly_timeout: float, max_buffered_bytes: int, idle_timeout: float
    ) -> None:
        self.max_connections = max_connections
        self.assembly_timeout = assembly_timeout
        self.max_buffered_bytes = max_buffered_bytes
        self.idle_timeout = idle_timeout
        self.buffered = 0
        """Bytes all connections hold now of messages not read yet (what ``max_buffered_bytes`` bounds)."""
        self.peak_buffered = 0
        self.refused = 0
        """Handshakes answered 503 because ``max_connections`` were open."""
        self._connections: set[GuardedConnection] = set()
        """Every TCP connection, from its accept to its loss (handshakes under way included)."""
        self._admitted: set[GuardedConnection] = set()
        """The connections past the handshake, until their loss: what ``max_connections`` counts."""
        self._full_logged = False
        self._handshaking: dict[GuardedConnection, float] = {}
        """TCP connections whose HTTP request has not arrived, oldest first (websockets gives them 10 s)."""
        self.dropped_handshakes = 0
        """Connections dropped because ``max_connections`` others were waiting to send their HTTP request."""
        self._flood_logged = False
        self._trim_timer: asyncio.TimerHandle | None = None

    def _handshake_started(self, connection: GuardedConnection) -> None:
        self._handshaking[connection] = connection.loop.time()
        self._trim_handshakes(connection.loop)

    def _trim_handshakes(self, loop: asyncio.AbstractEventLoop) -> None:
        """Above ``max_connections`` TCP connections waiting to send their HTTP request, drop the oldest of them
        that waited HANDSHAKE_PATIENCE_S (a robot sends its request within a round trip: what waits that long is
        a flood's), and above HANDSHAKE_BURST times as many, the oldest at once. Each costs a file handle for
        websockets' 10 s open timeout without sending a byte, so a flood would run the process out of them."""
        if self._trim_timer is not None:  # one look-again at a time
            self._trim_timer.cancel()
            self._trim_timer = None
        now = loop.time()
        while len(self._handshaking) > self.max_connections:
            oldest, since = next(iter(self._handshaking.items()))
            if len(self._handshaking) <= HANDSHAKE_BURST * self.max_connections and now - since < HANDSHAKE_PATIENCE_S:
                # a burst of robots connecting at once: look again when the oldest has waited long enough
                self._trim_timer = loop.call_at(since + HANDSHAKE_PATIENCE_S, self._trim_handshakes, loop)
                return
            del self._handshaking[oldest]
            self.dropped_handshakes += 1
            if not self._flood_logged:  # once per flood, not once per dropped socket
                logger.warning(
                    "dropping handshakes: more than %d connections (--max-connections) sent no HTTP request; "
                    "the ones waiting longest are dropped",
                    self.max_connections,
                )
                self._flood_logged = True
            oldest.transport.abort()

    def _watch_idle(self, connection: GuardedConnection) -> None:
        """Close ``connection`` with 1008 once it has sent no message for ``idle_timeout`` (its close line, logged
        by the handler, names why)."""

        def check() -> None:
            connection.idle_timer = None
            if connection.failed or connection.protocol.state not in (OPEN, CONNECTING):
                return
            due = connection.last_active + self.idle_timeout
            if connection.busy or connection.loop.time() < due or connection.protocol.state is CONNECTING:
                connection.idle_timer = connection.loop.call_at(max(due, connection.loop.time() + 0.01), check)
                return
            connection.fail(CloseCode.POLICY_VIOLATION, f"no request within --idle-timeout {self.idle_timeout:g} s")
            self._account(connection)

        connection.last_active = connection.loop.time()
        connection.idle_timer = connection.loop.call_at(connection.last_active + self.idle_timeout, check)

    def _account(self, connection: GuardedConnection) -> None:
        if connection not in self._connections:  # gone already: it holds nothing
            return
        now = connection.buffered()
        self.buffered += now - connection.held
        connection.held = now
        # the handshake has its own timeout (websockets' open_timeout): only an open connection's messages are timed
        opened = connection.protocol.state is OPEN
        mid_message = opened and (connection.partial > 0 or connection._frame_bytes() > 0)
        if not mid_message or connection.failed:
            connection.started = None
        elif connection.started is None:
            connection.started = connection.loop.time()
            self._watch(connection, connection.started)
        while self.buffered > self.max_buffered_bytes:
            largest = max(self._connections, key=lambda c: c.held)
            if largest.held == 0:
                break
            logger.warning(
                "connection %d: closed (1013): all connections hold %d unread bytes, over --max-buffered-bytes %d; "
                "it held the most (%d)",
                largest.number,
                self.buffered,
                self.max_buffered_bytes,
                largest.held,
            )
            largest.fail(CloseCode.TRY_AGAIN_LATER, "the server's receive buffers are full; send again later")
            self.buffered -= largest.held
            largest.held = 0
        self.peak_buffered = max(self.peak_buffered, self.buffered)

    def _watch(self, connection: GuardedConnection, started: float) -> None:
        def check() -> None:
            connection.timer = None
            if connection.started is None or connection.failed or connection.protocol.state is not OPEN:
                return
            if connection.started != started:  # that message ended; another one is arriving
                self._watch(connection, connection.started)
                return
            logger.warning(
                "connection %d: closed (1008): a message was not finished within %g s (%d bytes received)",
                connection.number,
                self.assembly_timeout,
                connection.held,
            )
            connection.fail(
                CloseCode.POLICY_VIOLATION, f"a message was not finished within {self.assembly_timeout:g} s"
            )
            self._account(connection)

        if connection.timer is not None:
            connection.timer.cancel()
        connection.timer = connection.loop.call_at(started + self.assembly_timeout, check)

    def _lost(self, connection: GuardedConnection) -> None:
        self.buffered -= connection.held
        connection.held = 0
        self._connections.discard(connection)
        self._admitted.discard(connection)
        self._handshaking.pop(connection, None)
        if len(self._admitted) < self.max_connections:
            self._full_logged = False
        if not self._handshaking:
            self._flood_logged = False
            if self._trim_timer is not None:
                self._trim_timer.cancel()
                self._trim_timer = None

    def _admit(self, connection: ServerConnection) -> Response | None:
        """The handshake's last check: None admits ``connection``; the server full, a 503 response."""
        if len(self._admitted) >= self.max_connections:
            self.refused += 1
            if not self._full_logged:  # once each time the server fills up, not once per refused robot
                logger.warning(
                    "refusing connections (503): %d are open, the most --max-connections allows", self.max_connections
                )
                self._full_logged = True
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"the server holds its most connections ({self.max_connections}); try again later\n",
            )
        if isinstance(connection, GuardedConnection):
            self._admitted.add(connection)
            self._watch_idle(connection)
        return None


__all__ = [
    "ACCEPT_ERROR_EVERY_S",
    "HANDSHAKE_BURST",
    "HANDSHAKE_PATIENCE_S",
    "AcceptErrors",
    "ConnectionLimits",
    "GuardedConnection",
]
