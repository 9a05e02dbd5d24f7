"""`fasa serve`: a policy behind an openpi-compatible websocket, one FASA controller per connection.

The networking only: the handshake (API key, /healthz), each connection's message loop, the
connection limits (:mod:`fasa.serve.limits`) and the shutdown. What a request does, from its
validated arrays to its reply map, is the policy side's (:mod:`fasa.serve.service`), which runs
it through the connection's own :class:`~fasa.runtime.FASARuntime`.

Bad input never reaches torch: :func:`fasa.serve.protocol.validate_request` answers it with a
one-line text frame and the connection stays open; a message over the size limit closes its
own connection (1009); other connections notice nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import logging
import signal
import threading
import time
from typing import Any
from urllib.parse import urlsplit

import websockets
from websockets.asyncio.server import ServerConnection, serve
from websockets.frames import CloseCode
from websockets.http11 import Request as HttpRequest
from websockets.protocol import OPEN

from fasa.serve.limits import AcceptErrors, ConnectionLimits, GuardedConnection
from fasa.serve.loading import load_service
from fasa.serve.protocol import (
    DEFAULT_ASSEMBLY_TIMEOUT_S,
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_BUFFERED_BYTES,
    DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_SHUTDOWN_GRACE_S,
    SHUTDOWN_CLOSE_S,
    ProtocolError,
    one_line,
    packb,
    unpackb,
    validate_request,
)
from fasa.serve.service import PolicyService, Session, request_spec

logger = logging.getLogger("fasa.serve")


def _close_text(connection: ServerConnection) -> str:
    """The close code (and reason) of a closed connection, as its log line names it."""
    close = connection.protocol.close_sent or connection.protocol.close_rcvd
    if close is None:
        return "code 1006 (no close frame)"
    return f"code {close.code}" + (f" ({close.reason})" if close.reason else "")


class PolicyServer(ConnectionLimits):
    """The websocket server around a :class:`PolicyService`.

    ``api_key``: refuse a handshake without exactly one ``Authorization: Api-Key KEY`` header (what
    openpi's client sends; the scheme in any case) with 401. ``max_message_bytes``: the largest
    message read; a bigger one closes its connection with 1009 (message too big).
    ``max_connections``: connections held at most; a handshake above it is answered 503.
    ``assembly_timeout``: seconds a message may take to arrive whole, else its connection closes
    with 1008. ``max_buffered_bytes``: what all connections together may hold of messages not read
    yet; above it the connection holding the most closes with 1013 (try again later). ``idle_timeout``:
    seconds a connection may send no message, else it closes with 1008. As many TCP connections as
    ``max_connections`` may wait to send their HTTP request; one more drops the one waiting longest.
    """

    def __init__(
        self,
        service: PolicyService,
        *,
        api_key: str | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_connections: int = DEFAULT_MAX_CONNECTIONS,
        assembly_timeout: float = DEFAULT_ASSEMBLY_TIMEOUT_S,
        max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES,
        idle_timeout: float = DEFAULT_IDLE_TIMEOUT_S,
    ) -> None:
        if max_message_bytes < 1 or max_connections < 1 or max_buffered_bytes < 1 or not assembly_timeout > 0:
            raise ValueError(
                "max_message_bytes, max_connections and max_buffered_bytes must be >= 1 and assembly_timeout > 0, "
                f"got {max_message_bytes}, {max_connections}, {max_buffered_bytes}, {assembly_timeout}"
            )
        if not idle_timeout > 0:
            raise ValueError(f"idle_timeout must be > 0, got {idle_timeout}")
        super().__init__(max_connections, assembly_timeout, max_buffered_bytes, idle_timeout)
        self.service = service
        self.api_key = api_key
        self.max_message_bytes = max_message_bytes
        self.requests = 0
        self.errors = 0
        self.in_flight = 0
        self.stopping = False
        self.accept_errors: AcceptErrors | None = None
        """What ``running`` counts of accept() failing for want of file handles (logged one line a minute)."""

    # -- the handshake --------------------------------------------------------------------
    def _authorized(self, request: HttpRequest) -> bool:
        sent = request.headers.get_all("Authorization")
        if len(sent) != 1:  # two keys are no key: which one would count?
            return False
        scheme, _, key = sent[0].strip().partition(" ")
        # RFC 7235: the scheme is case-insensitive; websockets decodes header bytes with surrogateescape
        return scheme.lower() == "api-key" and hmac.compare_digest(
            key.strip().encode("utf-8", "surrogateescape"), self.api_key.encode("utf-8", "surrogateescape")
        )

    def _process_request(self, connection: ServerConnection, request: HttpRequest):
        path = urlsplit(request.path).path
        if path == "/healthz":
            if self.stopping:
                return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "shutting down\n")
            if not self.service.worker.alive:
                return connection.respond(
                    http.HTTPStatus.SERVICE_UNAVAILABLE, "the batching worker has stopped; restart the server\n"
                )
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if path != "/":
            return connection.respond(http.HTTPStatus.NOT_FOUND, f"no endpoint {path}; the policy is at /\n")
        if self.api_key is not None and not self._authorized(request):
            logger.info("refused a connection from %s: missing or wrong API key", _address(connection))
            return connection.respond(
                http.HTTPStatus.UNAUTHORIZED,
                "missing or wrong API key (send one header Authorization: Api-Key KEY)\n",
            )
        return self._admit(connection)

    # -- one connection -------------------------------------------------------------------
    async def _handler(self, connection: ServerConnection) -> None:
        service = self.service
        session = service.open_session()
        if isinstance(connection, GuardedConnection):
            connection.number = session.number
        closed = asyncio.ensure_future(connection.wait_closed())
        served = 0
        logger.info("connection %d from %s opened", session.number, _address(connection))
        try:
            await connection.send(packb(service.metadata()))
            async for message in connection:
                if isinstance(connection, GuardedConnection):
                    connection.message_read()
                if self.stopping:  # a request that arrives after SIGTERM is not started
                    await connection.close(CloseCode.GOING_AWAY, "the server is shutting down")
                    break
                self.in_flight += 1
                if isinstance(connection, GuardedConnection):
                    connection.answering(True)
                try:
                    if isinstance(message, str):
                        raise ProtocolError("expected a binary msgpack message, got a text frame")
                    request = validate_request(unpackb(message), service.spec)
                    reply = packb(await service.infer(session, request, closed))
                except ProtocolError as error:
                    self.errors += 1
                    text = one_line(str(error))
                    logger.info("connection %d: refused a request: %s", session.number, text)
                    await connection.send(text)
                    continue
                except ConnectionAbortedError:
                    break
                except Exception as error:  # a failure inside one request answers that request only
                    self.errors += 1
                    text = one_line(f"request failed: {type(error).__name__}: {error}")
                    logger.warning("connection %d: %s", session.number, text)
                    logger.debug("connection %d: the failed request's traceback", session.number, exc_info=True)
                    await connection.send(text)
                    continue
                finally:
                    self.in_flight -= 1
                    if isinstance(connection, GuardedConnection):
                        connection.answering(False)
                self.requests += 1
                served += 1
                await connection.send(reply)
                if self.stopping:
                    await connection.close(CloseCode.GOING_AWAY, "the server is shutting down")
                    break
        except websockets.ConnectionClosed:
            pass
        finally:
            closed.cancel()
            service.close_session(session)
            logger.info("connection %d closed, %s, after %d requests", session.number, _close_text(connection), served)

    @contextlib.asynccontextmanager
    async def running(self, host: str = "127.0.0.1", port: int = 8000):
        """Serve while inside the block; yields the websockets server (its port: ``sockets[0]``)."""
        connection_class = type("Connection", (GuardedConnection,), {"guard": self})
        loop = asyncio.get_running_loop()
        # out of file handles: one line a minute, not a traceback a second; it stays the loop's handler after the
        # block, as an accept retry asyncio scheduled may still fire once the server has closed
        self.accept_errors = AcceptErrors(loop.get_exception_handler())
        loop.set_exception_handler(self.accept_errors)
        async with serve(
            self._handler,
            host,
            port,
            compression=None,
            max_size=self.max_message_bytes,
            process_request=self._process_request,
            create_connection=connection_class,
        ) as server:
            yield server

    async def shutdown(self, server: Any, grace: float = DEFAULT_SHUTDOWN_GRACE_S, hurry: Any = None) -> None:
        """Stop accepting, give requests in flight ``grace`` seconds, then close every connection with 1001.

        ``hurry``: an asyncio.Event that ends the grace period early (a second signal).
        """
        self.stopping = True
        server.close(close_connections=False)  # no new connections; handshakes under way get 503
        logger.warning("shutting down: no new connections; %d requests in flight get up to %g s", self.in_flight, grace)
        deadline = time.monotonic() + grace
        while self.in_flight and time.monotonic() < deadline and not (hurry is not None and hurry.is_set()):
            await asyncio.sleep(0.01)
        if self.in_flight:
            logger.warning("shutting down: %d requests still in flight are cancelled", self.in_flight)
        open_now = [c for c in list(self._admitted) if c.protocol.state is OPEN]
        reason = "the server is shutting down"
        closing = [asyncio.ensure_future(c.close(CloseCode.GOING_AWAY, reason)) for c in open_now]
        # every close handshake, the handlers' own included, gets SHUTDOWN_CLOSE_S; then what is left is dropped
        lost = [c.connection_lost_waiter for c in list(self._admitted)]
        if lost:
            await asyncio.wait(lost, timeout=SHUTDOWN_CLOSE_S)
        for connection in list(self._connections):  # a client silent to the close frame, a handshake still arriving
            if not connection.connection_lost_waiter.done():
                connection.transport.abort()
        await asyncio.gather(*closing, return_exceptions=True)
        await server.wait_closed()
        logger.warning("shut down: %d requests served, %d connections closed with 1001", self.requests, len(open_now))

    async def serve_forever(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        announce: bool = True,
        grace: float = DEFAULT_SHUTDOWN_GRACE_S,
    ) -> str:
        """Serve until SIGTERM or SIGINT, then :meth:`shutdown`; returns the signal's name.

        SIGTERM is what ``docker stop``, systemd and Kubernetes send; both signals take the same path.
        A second signal cuts the grace period short.
        """
        loop = asyncio.get_running_loop()
        stop, hurry = asyncio.Event(), asyncio.Event()
        received: list[str] = []

        def on_signal(number: int) -> None:
            received.append(signal.Signals(number).name)
            (hurry if stop.is_set() else stop).set()

        for number in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(number, on_signal, number)
        try:
            async with self.running(host, port) as server:
                if announce:
                    bound = server.sockets[0].getsockname()
                    print(f"serving ws://{bound[0]}:{bound[1]}/ (GET /healthz answers 200)", flush=True)
                await stop.wait()
                logger.warning("received %s", received[0])
                await self.shutdown(server, grace, hurry)
        finally:
            for number in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(number)
        return received[0]


def _address(connection: ServerConnection) -> str:
    address = connection.remote_address
    return f"{address[0]}:{address[1]}" if isinstance(address, tuple) and len(address) >= 2 else str(address)


class ServerThread:
    """A :class:`PolicyServer` on a background thread with its own event loop (tests, notebooks).

    Binds ``host`` on ``port`` (0: a free port the OS picks); ``url`` is where it listens.
    """

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0, timeout: float = 30.0) -> None:
        self.server = server
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.port: int | None = None
        self.host = host
        self._thread = threading.Thread(target=self._run, args=(host, port), name="fasa-serve", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"the server did not start within {timeout} s")
        if self._error is not None:
            raise self._error

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _run(self, host: str, port: int) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            self._stop = asyncio.Event()
            try:
                async with self.server.running(host, port) as server:
                    self.port = server.sockets[0].getsockname()[1]
                    self._ready.set()
                    await self._stop.wait()
            except BaseException as error:
                self._error = error
                self._ready.set()

        self._loop.run_until_complete(main())
        self._loop.close()

    def close(self, timeout: float = 10.0) -> None:
        if self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)

    def __enter__(self) -> ServerThread:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["PolicyServer", "PolicyService", "ServerThread", "Session", "load_service", "request_spec"]
