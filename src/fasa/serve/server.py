"""`fasa serve`: a policy behind an openpi-compatible websocket, one FASA controller per connection.

Each connection is one robot: it gets its own :class:`~fasa.runtime.FASARuntime` (its
controller and request count), made when it connects and dropped when it goes. A request
runs the runtime's own pieces, as ``FASARuntime.act`` does: the policy's encoder once, then
``controller.step(Feedback(...))``; but instead of ``policy.generate`` the sample goes to
the continuous batcher (:mod:`fasa.serve.batching`), where it is denoised together with
the other connections' samples at their own step counts. All torch work (encoder,
controller, denoiser) runs on the batcher's thread, so the event loop keeps accepting,
validating and answering while a batch denoises.

A request with ``seed`` draws its noise from ``torch.Generator().manual_seed(seed)``: denoised
alone it gives bit for bit the actions of ``FASARuntime.act(observation, force,
generator=torch.Generator().manual_seed(seed))`` at the same controller state; batched with
others, the same within the denoiser's floating-point reductions (1e-5). A request without
``seed`` gets a random one, which the reply names. Non-finite actions are sampled once more at
``max_steps`` from the same noise, as the runtime does.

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
import math
import secrets
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import websockets
from websockets.asyncio.server import ServerConnection, serve
from websockets.frames import CloseCode
from websockets.http11 import Request as HttpRequest
from websockets.protocol import OPEN

from fasa.config import FASAConfig
from fasa.runtime import ActionResult, FASARuntime, policy_batching, policy_option
from fasa.serve.batching import BatchWorker, ContinuousBatch, SampleRequest, SampleResult, batching_for
from fasa.serve.limits import AcceptErrors, ConnectionLimits, GuardedConnection
from fasa.serve.protocol import (
    DEFAULT_ASSEMBLY_TIMEOUT_S,
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_BUFFERED_BYTES,
    DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_SHUTDOWN_GRACE_S,
    FORCE_SHAPE,
    SHUTDOWN_CLOSE_S,
    STATE_LIMIT_STD,
    ArraySpec,
    ProtocolError,
    Request,
    RequestSpec,
    one_line,
    packb,
    unpackb,
    validate_request,
)

logger = logging.getLogger("fasa.serve")


def request_spec(policy: Any) -> RequestSpec:
    """The observation keys of a policy's requests: ``state``, and ``rgb`` for a camera policy (FASAPolicy's optional
    members: a policy without ``obs_dim`` takes a state of any length, which its encoder checks)."""
    horizon, obs_dim = policy_option(policy, "obs_horizon"), policy_option(policy, "obs_dim")
    observation = {"state": ArraySpec((horizon, obs_dim), "float32")}
    if policy_option(policy, "uses_images"):
        size = policy_option(policy, "image_size")
        observation["rgb"] = ArraySpec((horizon, size, size, 3), "uint8")
    bounds = {}
    normalizer = getattr(policy, "normalizer", None)  # a DiffusionPolicy's: the states its statistics represent
    shape = getattr(getattr(normalizer, "mean", None), "shape", None)
    if hasattr(normalizer, "std") and obs_dim is not None and shape is not None and tuple(shape) == (obs_dim,):
        mean, std = normalizer.mean.numpy().astype(np.float64), normalizer.std.numpy().astype(np.float64)
        limit = np.finfo(np.float32).max
        low = np.clip(mean - STATE_LIMIT_STD * std, -limit, limit).astype(np.float32)
        high = np.clip(mean + STATE_LIMIT_STD * std, -limit, limit).astype(np.float32)
        bounds["state"] = (low, high)
    return RequestSpec(observation=observation, finite=("state",), bounds=bounds)


def _number(value: float | None) -> float | None:
    return None if value is None else float(value)


@dataclass
class Session:
    """One connection's robot: its runtime (controller, request count since reset)."""

    runtime: FASARuntime
    number: int


class PolicyService:
    """The policy side of the server: sessions, request validation, the batcher (no networking).

    ``use_force=False`` ignores a request's force, as ``fasa eval`` does for a force-free mode.
    """

    def __init__(
        self,
        policy: Any,
        config: FASAConfig,
        *,
        name: str,
        mode: str,
        sampler: str,
        max_batch: int | None = None,
        use_force: bool = True,
    ) -> None:
        self.policy = policy
        self.config = config
        self.name, self.mode, self.sampler_name = name, mode, sampler
        self.max_batch = max_batch
        self.use_force = use_force
        self.spec = request_spec(policy)
        FASARuntime(policy, config)  # refuses a config whose K is not the policy's, before anything starts
        batching = policy_batching(policy)
        self.batch: ContinuousBatch | None = None
        """The continuous batcher of a policy with ``batching()``; None: one request at a time (SerialWorker)."""
        self.finish = batching.finish if batching is not None else None
        if batching is not None:
            kernel, denoiser = batching_for(batching.sampler, batching.denoiser, batching.timestep_dtype)
            self.batch = ContinuousBatch(denoiser, kernel, batching.sample_shape, max_batch)
            self.worker: BatchWorker | SerialWorker = BatchWorker(self.batch)
        else:
            self.worker = SerialWorker()
        self.action_shape = policy_option(policy, "action_shape")
        self._sessions: dict[int, Session] = {}
        self._lock = threading.Lock()
        self._opened = 0
        self.weights: str | None = None
        """Which weights it serves (``fasa.io.weights_digest`` of the checkpoint folder; None: not from a folder)."""

    # -- sessions -----------------------------------------------------------------------
    def open_session(self) -> Session:
        with self._lock:
            self._opened += 1
            session = Session(FASARuntime(self.policy, self.config), self._opened)
            self._sessions[session.number] = session
        return session

    def close_session(self, session: Session) -> None:
        with self._lock:
            self._sessions.pop(session.number, None)

    @property
    def sessions(self) -> int:
        """Connections open now (each holds one controller)."""
        with self._lock:
            return len(self._sessions)

    def close(self) -> None:
        self.worker.close()

    def warm_up(self, batch_sizes: int = 32) -> None:
        """Run the encoder and the denoiser at every batch size up to ``batch_sizes`` (or max_batch) twice.

        The first denoiser call at a new batch size builds its kernels; without this, the first
        requests that meet at each new batch size would carry that cost in their latency.
        """
        import torch

        if any(None in spec.shape for spec in self.spec.observation.values()):
            return  # a policy without obs_dim: no observation to warm up with (its first request pays)
        observation = {key: np.zeros(spec.shape, spec.dtype) for key, spec in self.spec.observation.items()}
        if self.batch is None:  # the unbatched path: two whole requests, and the chunk's shape for the metadata
            for _ in range(2):
                actions = FASARuntime(self.policy, self.config).act(self._observation_of(observation)).actions
            self.action_shape = tuple(np.shape(actions))
            return
        encoding = self.policy.encode(self._observation_of(observation))
        if self.action_shape is None:  # the chunk the batcher's finish cuts from one sample
            self.action_shape = tuple(np.shape(self.finish(torch.zeros(1, *self.batch.sample_shape))))
        largest = min(batch_sizes, self.max_batch or batch_sizes)
        denoiser = self.batch.denoiser
        with torch.inference_mode():
            for size in range(1, largest + 1):
                for _ in range(2):
                    denoiser(
                        torch.zeros(size, *self.batch.sample_shape),
                        torch.zeros(size, dtype=self.batch.kernel.timestep_dtype),
                        encoding.condition.repeat(size, 1),
                    )

    def metadata(self) -> dict:
        """The map a connection gets first."""
        from fasa import __version__

        tasks = policy_option(self.policy, "onehot_tasks")
        return {
            "server": "fasa",
            "fasa_version": __version__,
            "policy": self.name,
            "task": getattr(self.policy, "extra", {}).get("training", {}).get("task"),
            "observation": {key: spec.to_dict() for key, spec in self.spec.observation.items()},
            "optional": {
                "force": {"shape": list(FORCE_SHAPE), "dtype": "float32 or float64", "unit": "newtons"},
                "reset": "bool: true at an episode's first request (resets this connection's controller)",
                "seed": "int in [0, 2**64): this request's sampler noise",
            },
            "action_shape": list(self.action_shape) if self.action_shape is not None else None,
            "action_dtype": "float32",
            "base_steps": self.config.base_steps,
            "mode": self.mode,
            "sampler": self.sampler_name,
            "max_batch": self.max_batch,
            "fasa_config": self.config.to_dict(),
            # what `fasa eval --server` records of the run and needs to build the task's env
            "engine": policy_option(self.policy, "engine"),
            "weights": self.weights,
            "tasks": list(tasks) if tasks else None,
            "batching": self.batch is not None,
        }

    # -- one request --------------------------------------------------------------------
    def _observation(self, request: Request) -> Any:
        return self._observation_of(request.observation)

    def _observation_of(self, arrays: dict) -> Any:
        """What the policy's ``encode`` takes: the state stack, or for a camera policy the state and frames."""
        if policy_option(self.policy, "uses_images"):
            return {"state": arrays["state"], "rgb": arrays["rgb"]}
        return arrays["state"]

    def _prepare(self, session: Session, request: Request, seed: int):
        """The job's first half, on the batcher's thread: encode once, then the controller's decision."""
        import torch

        runtime = session.runtime

        def prepare() -> tuple[SampleRequest, dict]:
            if request.reset:
                runtime.reset()
            index = runtime.requests
            force = request.force if self.use_force else None
            encoding, decision, timing = runtime.decide(self._observation(request), force)
            context = {
                "encoding": encoding,
                "decision": decision,
                "request": index,
                "encode_ms": timing["encode"],
                "controller_ms": timing["controller"],
            }
            return SampleRequest(encoding.condition, decision.steps, torch.Generator().manual_seed(seed)), context

        return prepare

    def _retry(self, condition: Any, steps: int, seed: int):
        import torch

        def prepare() -> tuple[SampleRequest, dict]:
            return SampleRequest(condition, steps, torch.Generator().manual_seed(seed)), {}

        return prepare

    async def _await(self, job, closed: asyncio.Future | None) -> SampleResult:
        """The job's result; should the connection close first, the job leaves the batch and this raises."""
        result = asyncio.wrap_future(job.future)
        if closed is None:
            return await result
        done, _ = await asyncio.wait({result, closed}, return_when=asyncio.FIRST_COMPLETED)
        if result not in done:
            job.abandon()
            result.cancel()
            raise ConnectionAbortedError("the client went away mid-request")
        return result.result()

    async def infer(self, session: Session, request: Request, closed: asyncio.Future | None = None) -> dict:
        """One validated request through the batcher: the reply map."""
        if not self.worker.alive:
            raise RuntimeError("the batching worker has stopped; restart the server")
        seed = request.seed if request.seed is not None else secrets.randbits(63)
        if self.batch is None:
            return await self._infer_alone(session, request, seed, closed)
        received = time.perf_counter()
        first = await self._await(self.worker.submit(self._prepare(session, request, seed)), closed)
        context = first.context
        decision = context["decision"]
        actions = self.finish(first.sample)
        steps, retried, results = decision.steps, False, [first]
        if not np.isfinite(actions).all():
            # as FASARuntime.act: once more at max_steps from the same noise, then give up
            retried, steps = True, self.config.max_steps
            again = await self._await(
                self.worker.submit(self._retry(context["encoding"].condition, steps, seed)), closed
            )
            results.append(again)
            actions = self.finish(again.sample)
            if not np.isfinite(actions).all():
                raise FloatingPointError(
                    f"request {context['request']} since reset sampled non-finite actions at {decision.steps} "
                    f"steps and again at the retry with max_steps={steps}"
                )
        sizes = [size for result in results for size in result.batch_sizes]
        denoise_ms = sum(result.denoise_ms for result in results)
        queue_ms = sum(result.queue_ms for result in results)
        infer_ms = (time.perf_counter() - received) * 1e3 - queue_ms
        timing = {
            "encode_ms": context["encode_ms"],
            "controller_ms": context["controller_ms"],
            "denoise_ms": denoise_ms,
        }
        return _reply(actions, decision, steps, retried, context["request"], seed, infer_ms, queue_ms, timing, sizes)

    async def _infer_alone(self, session: Session, request: Request, seed: int, closed: asyncio.Future | None) -> dict:
        """One request of a policy without ``batching()``: the whole of ``FASARuntime.act`` on the worker's thread
        (encode, decide, ``generate``, the retry at max_steps), one request at a time."""
        import torch

        runtime = session.runtime
        received = time.perf_counter()

        def act() -> tuple[float, int, ActionResult]:
            started = time.perf_counter()
            if request.reset:
                runtime.reset()
            index = runtime.requests
            force = request.force if self.use_force else None
            generator = torch.Generator().manual_seed(seed)
            return started, index, runtime.act(self._observation(request), force, generator=generator)

        started, index, result = await self._await(self.worker.submit(act), closed)
        queue_ms = (started - received) * 1e3
        infer_ms = (time.perf_counter() - received) * 1e3 - queue_ms
        t = result.timing_ms
        timing = {"encode_ms": t["encode"], "controller_ms": t["controller"], "denoise_ms": t["denoise"] + t["retry"]}
        calls = result.decision.steps + (result.steps if result.retried else 0)
        return _reply(
            result.actions,
            result.decision,
            result.steps,
            result.retried,
            index,
            seed,
            infer_ms,
            queue_ms,
            timing,
            [1] * int(calls),
        )


class SerialWorker:
    """The unbatched path: one thread runs each submitted function in arrival order (all of a policy's torch work on
    one thread, as the batcher does), for a policy that offers no ``batching()``."""

    def __init__(self, name: str = "fasa-serial") -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(1, thread_name_prefix=name)
        self._closed = False

    def submit(self, work: Any) -> _SerialJob:
        if self._closed:
            raise RuntimeError("the serial worker is stopped")
        return _SerialJob(self._pool.submit(work))

    @property
    def alive(self) -> bool:
        return not self._closed

    def close(self, timeout: float = 10.0) -> None:
        """Stop after the request in flight; requests still queued fail."""
        self._closed = True
        self._pool.shutdown(wait=True, cancel_futures=True)


@dataclass
class _SerialJob:
    future: Any

    def abandon(self) -> None:
        """The client went away: a request still queued is dropped (one already running finishes unread)."""
        self.future.cancel()


def _reply(
    actions: Any,
    decision: Any,
    steps: int,
    retried: bool,
    request: int,
    seed: int,
    infer_ms: float,
    queue_ms: float,
    timing: dict,
    sizes: list[int],
) -> dict:
    """The reply map of one request (the batched and the unbatched path alike)."""
    return {
        "actions": np.ascontiguousarray(actions, dtype=np.float32),
        "fasa": {
            "steps": int(steps),
            "fallback": bool(decision.fallback),
            "s_min": float(decision.s_min),
            "s_max": float(decision.s_max),
            "alpha": float(decision.alpha),
            "motion_index": float(decision.motion_index),
            "delta_vision": _number(decision.delta_vision),
            "delta_force": _number(decision.delta_force),
            "s_opt": float(decision.s_opt),
            "decided_steps": int(decision.steps),
            "retried": retried,
            "request": request,
            "seed": seed,
        },
        "server_timing": {
            "infer_ms": infer_ms,
            "queue_ms": queue_ms,
            **timing,
            "batch_mean": float(np.mean(sizes)) if sizes else math.nan,
            "batch_max": max(sizes, default=0),
            "denoiser_calls": len(sizes),
        },
    }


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


def load_service(
    policy_dir: str,
    *,
    sampler: str = "ddim",
    base_steps: int = 16,
    mode: str = "fasa",
    max_batch: int | None = 32,
    trace: bool = True,
    warm_up: bool = True,
    policy_format: str = "fasa",
) -> PolicyService:
    """A service for a policy under an evaluation mode (``fasa eval``'s names; not static-match).

    ``policy_format`` (:mod:`fasa.policies.formats`): ``fasa``, a checkpoint folder, loaded through the project's
    safetensors + JSON loader only; ``python``, ``MODULE:FACTORY`` or ``path/to/file.py:FACTORY`` returning a
    FASAPolicy. User mistakes are UsageErrors.
    """
    from fasa.errors import UsageError
    from fasa.eval.modes import parse_mode

    entry = _serve_format(policy_format)
    if parse_mode(mode).kind == "static-match":
        raise UsageError(f"{mode} needs a measured run; serve a fixed schedule with static-N instead")
    if entry.name == "fasa":
        policy, config, name, weights = _load_checkpoint(policy_dir, sampler, base_steps, mode, trace)
    else:
        policy, config, name, weights = _load_python(policy_dir, sampler, base_steps, mode, trace)
    service = PolicyService(
        policy,
        config,
        name=name,
        mode=mode,
        sampler=sampler,
        max_batch=max_batch,
        use_force=config.w_force > 0,
    )
    service.weights = weights
    if warm_up:
        service.warm_up()
    return service


def _serve_format(name: str) -> Any:
    from fasa.policies.formats import policy_format

    return policy_format(name, "fasa serve", ("fasa", "python"))


def _refuse_probe(mode: str, config: FASAConfig) -> None:
    from fasa.errors import UsageError

    if config.probe_tau is not None:
        # the probe's two evaluations decide a request's steps mid-sampling, which the batcher does not do
        raise UsageError(f"{mode}: fasa serve does not run the denoiser-consistency probe; serve another mode")


def _load_checkpoint(policy_dir: str, sampler: str, base_steps: int, mode: str, trace: bool) -> tuple:
    """The project's checkpoint folder: (policy, config, name, weights)."""
    from pathlib import Path

    from fasa.eval.modes import runnable_configs
    from fasa.io import read_json_object, weights_digest
    from fasa.paths import require_policy
    from fasa.policies.formats import check_sampler, policy_config

    folder = require_policy(Path(policy_dir))
    meta = read_json_object(folder / "config.json")
    trained = policy_config(folder)
    check_sampler(folder, trained, sampler)
    config = runnable_configs([mode], base_steps, meta.get("fasa_stats"), trained.max_steps)[mode]
    _refuse_probe(mode, config)
    policy = _serve_format("fasa").load(str(folder), sampler, base_steps)
    if trace:
        policy.trace_for_inference()
    return policy, config, folder.name, weights_digest(folder)


def _load_python(spec: str, sampler: str, base_steps: int, mode: str, trace: bool) -> tuple:
    """A user's FASAPolicy from its factory: (policy, config, name, weights). ``trace`` asks for its use_engine's
    traced engine where it has one (a policy without runs as it is)."""
    from fasa.eval.modes import runnable_configs
    from fasa.runtime import policy_option

    policy = _serve_format("python").load(spec, sampler, base_steps)
    config = runnable_configs([mode], base_steps, policy_option(policy, "fasa_stats"), None)[mode]
    _refuse_probe(mode, config)
    if trace and callable(getattr(policy, "use_engine", None)):
        policy.use_engine("traced", "cpu")
    return policy, config, spec, None


__all__ = ["PolicyServer", "PolicyService", "ServerThread", "Session", "load_service", "request_spec"]
