"""`fasa serve`'s limits on what clients may hold: open connections, the time one message may take to
arrive, and the bytes all connections together hold unread.

:class:`GuardedConnection` counts, per connection, what websockets holds that the handler has not read
(a frame still arriving, the fragments of a message being assembled, whole messages queued);
:class:`ConnectionLimits` (the server's base) sums it over all connections and closes the largest
holder with 1013 above ``max_buffered_bytes``, closes a connection whose message takes longer than
``assembly_timeout`` with 1008, and answers a handshake above ``max_connections`` with 503.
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
from websockets.protocol import OPEN

logger = logging.getLogger("fasa.serve")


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

    def _frame_bytes(self) -> int:
        # a frame whose payload is still arriving waits in the protocol's reader (websockets' StreamReader)
        return len(getattr(getattr(self.protocol, "reader", None), "buffer", b""))

    def buffered(self) -> int:
        if self.failed:
            return 0
        return self.partial + sum(self.complete) + self._frame_bytes()

    def process_event(self, event: Any) -> None:
        super().process_event(event)
        if isinstance(event, Frame) and event.opcode in DATA_OPCODES:
            self.partial += len(event.data)
            if event.fin:
                self.complete.append(self.partial)
                self.partial, self.started = 0, None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        self.guard._connections.add(self)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self.guard._account(self)

    def message_read(self) -> None:
        """The handler took the oldest whole message."""
        if self.complete:
            self.complete.popleft()
        self.guard._account(self)

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        self.partial, self.started = 0, None
        self.complete.clear()
        if self.timer is not None:
            self.timer.cancel()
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

    ``max_connections``: connections held at most; a handshake above it is answered 503.
    ``assembly_timeout``: seconds a message may take to arrive whole, else its connection closes with
    1008. ``max_buffered_bytes``: what all connections together may hold of messages not read yet;
    above it the connection holding the most closes with 1013 (try again later).
    """

    def __init__(self, max_connections: int, assembly_timeout: float, max_buffered_bytes: int) -> None:
        self.max_connections = max_connections
        self.assembly_timeout = assembly_timeout
        self.max_buffered_bytes = max_buffered_bytes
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
        if len(self._admitted) < self.max_connections:
            self._full_logged = False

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
        return None


__all__ = ["ConnectionLimits", "GuardedConnection"]
