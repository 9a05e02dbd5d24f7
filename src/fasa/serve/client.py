"""A light client for `fasa serve`, shaped like openpi's ``WebsocketClientPolicy``.

``WebsocketClientPolicy(host, port, api_key)`` connects as openpi's client does (no
compression, no size limit on replies, ``Authorization: Api-Key KEY`` when a key is given),
reads the server's metadata map, and ``infer(obs)`` sends one msgpack request and returns the
reply map; a text frame from the server (its error message) raises :class:`ServerError`,
a RuntimeError as openpi's client raises; no reply within ``timeout`` seconds raises :class:`ServerTimeout`.
A server not up yet, full (HTTP 503), or dropping handshakes under a flood is retried; unlike openpi's
client it gives up after ``connect_timeout`` seconds instead of retrying forever.

:class:`RemoteRuntime` puts a connection where ``fasa.eval.rollout.run_episode`` expects a
``FASARuntime``, so a closed-loop episode can run through the server with the same seeds; its ``act`` takes a
:class:`~fasa.request.Guide` too, sent as the request's ``prefix`` and ``delay`` (:mod:`fasa.serve.protocol`).

:class:`AsyncRobotLoop` is a robot's asynchronous control loop over a server: the real-time executor
(:mod:`fasa.executor`) over a RemoteRuntime, so the robot takes an action every control period while the server
computes the next chunk, inpainted so that it agrees with the actions executed meanwhile.

Needs numpy, msgpack and websockets; no torch.
"""

from __future__ import annotations

import inspect
import os
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
import websockets.sync.client
from websockets.exceptions import InvalidMessage, InvalidStatus

from fasa.serve.protocol import packb, unpackb

if TYPE_CHECKING:
    from fasa.executor import EpisodeStats, RunStats
    from fasa.request import Guide

API_KEY_VARIABLE = "FASA_API_KEY"


def api_key_or_env(given: str | None) -> str | None:
    """The API key of fasa serve, loadtest and eval --server: ``given``, else $FASA_API_KEY when set and not
    empty, else None."""
    if given is not None:
        return given
    return os.environ.get(API_KEY_VARIABLE) or None


# websockets 17 deprecates holding a connection outside a with-block unless legacy=True says so; older
# versions hold it that way without the flag (and refuse it)
_LEGACY = {"legacy": True} if "legacy" in inspect.signature(websockets.sync.client.connect).parameters else {}


def connect(uri: str, **kwargs: Any) -> websockets.sync.client.ClientConnection:
    """A synchronous websocket connection kept open until closed (as openpi's client keeps it)."""
    return websockets.sync.client.connect(uri, **kwargs, **_LEGACY)


class ServerError(RuntimeError):
    """The server answered a request with an error message (a text frame)."""

    def __init__(self, message: str) -> None:
        super().__init__(f"Error in inference server:\n{message}")
        self.message = message

    def __reduce__(self) -> tuple:
        # rebuilt from the server's message alone when it crosses from a worker process (else the prefix doubles)
        return (ServerError, (self.message,))


class ServerTimeout(TimeoutError):
    """The server sent no reply within the client's ``timeout`` (one line: which server, how long)."""


class WebsocketClientPolicy:
    """A synchronous connection to a policy server: ``infer(obs) -> dict``, ``get_server_metadata()``."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = None,
        api_key: str | None = None,
        *,
        connect_timeout: float = 30.0,
        timeout: float | None = None,
    ) -> None:
        self._uri = host if host.startswith("ws") else f"ws://{host}"
        if port is not None:
            self._uri += f":{port}"
        self._timeout = timeout
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        deadline = time.monotonic() + connect_timeout
        while True:
            try:
                self._ws = connect(
                    self._uri, compression=None, max_size=None, additional_headers=headers, open_timeout=connect_timeout
                )
                break
            except (ConnectionRefusedError, ConnectionResetError, InvalidMessage, InvalidStatus) as refused:
                # not up yet, up and full (503: its most connections, or shutting down), or dropping handshakes
                # under a flood (the TCP connection closed before any HTTP response): all say try again
                busy = isinstance(refused, InvalidStatus) and refused.response.status_code == 503
                if (isinstance(refused, InvalidStatus) and not busy) or time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)
        self._metadata = unpackb(self._ws.recv(timeout=connect_timeout))

    def get_server_metadata(self) -> dict:
        return self._metadata

    def infer(self, obs: dict) -> dict:
        """One request; returns the reply map (``actions``, ``fasa``, ``server_timing``)."""
        self._ws.send(packb(obs))
        try:
            reply = self._ws.recv(timeout=self._timeout)
        except TimeoutError:
            raise ServerTimeout(
                f"{self._uri}: no reply within {self._timeout:g} s (the server is stalled or overloaded)"
            ) from None
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def reset(self) -> None:
        """openpi's BasePolicy has it; here a request's ``reset: True`` resets the server's controller."""

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> WebsocketClientPolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteRuntime:
    """``FASARuntime``'s ``reset``/``act`` over a server connection, for ``run_episode``.

    ``act(observation, force, generator)`` sends ``generator.initial_seed()`` as the request's
    seed: ``run_episode`` makes a fresh ``torch.Generator().manual_seed(request_seed(...))`` per
    request (:func:`fasa.episodes.request_seed`), so the server draws the same noise. The first request
    after :meth:`reset` carries ``reset: True``.

    ``act(..., guide=...)`` asks the server for its window (``delay``; with the guide's target as ``prefix``) and
    returns the guide's length of it. A target's weights must be RTC's for some delay D (the ones
    :func:`fasa.request.rtc_weights` gives, as ``fasa eval --execution rtc`` and the executor make them): the
    request carries D and the server computes the same weights; other weights are a one-line UsageError.
    """

    def __init__(self, client: WebsocketClientPolicy) -> None:
        self.client = client
        meta = client.get_server_metadata()
        state = meta["observation"]["state"]["shape"]
        # what run_episode and the executor read of the policy (FASAPolicy's optional members): its observation
        # horizon, whether it takes frames, its chunk and the window a guided chunk may hold
        shape = meta.get("action_shape")
        self.policy = SimpleNamespace(
            obs_horizon=int(state[0]),
            uses_images="rgb" in meta["observation"],
            action_shape=tuple(shape) if shape is not None else None,
            guide_horizon=meta.get("guide_horizon"),
        )
        self._reset = True
        self.replies: list[dict] = []

    def reset(self) -> None:
        self._reset = True

    def act(
        self, observation: Any, force: np.ndarray | None = None, generator: Any = None, *, guide: Guide | None = None
    ):
        from fasa.controller import Decision
        from fasa.runtime import ActionResult

        request = dict(observation) if isinstance(observation, dict) else {"state": observation}
        request["state"] = np.asarray(request["state"], dtype=np.float32)
        if force is not None:
            request["force"] = np.asarray(force)
        if generator is not None:
            request["seed"] = int(generator.initial_seed())
        request["reset"] = self._reset
        if guide is not None:
            request.update(self._guide_fields(guide))
        started = time.perf_counter()
        reply = self.client.infer(request)
        total = (time.perf_counter() - started) * 1e3
        self._reset = False
        self.replies.append(reply)
        f, timing = reply["fasa"], reply["server_timing"]
        decision = Decision(
            steps=int(f.get("decided_steps", f["steps"])),
            s_min=f["s_min"],
            s_max=f["s_max"],
            alpha=f["alpha"],
            motion_index=f["motion_index"],
            s_opt=f["s_opt"],
            fallback=f["fallback"],
            delta_vision=f["delta_vision"],
            delta_force=f["delta_force"],
        )
        actions = reply["actions"] if guide is None else reply["actions"][: guide.length]
        return ActionResult(
            actions=actions,
            decision=decision,
            timing_ms={
                "encode": timing["encode_ms"],
                "controller": timing["controller_ms"],
                "denoise": timing["denoise_ms"],
                "retry": 0.0,
                "total": total,
            },
            retried=bool(f["retried"]),
            steps=int(f["steps"]),
        )

    def _guide_fields(self, guide: Guide) -> dict:
        """A guide as a request's ``delay`` and ``prefix`` (see the class), or a one-line UsageError."""
        from fasa.errors import UsageError
        from fasa.request import rtc_weights

        window = self.policy.guide_horizon
        if window is None:
            raise UsageError(
                f"{self.client._uri}: the server's policy cannot inpaint (its metadata has no guide_horizon)"
            )
        if guide.length > window:
            raise UsageError(f"a guide of {guide.length} actions exceeds the server's window of {window}")
        if guide.target is None:
            return {"delay": 0}
        target, weights = np.asarray(guide.target), np.asarray(guide.weights, dtype=np.float64)
        delay = int(np.argmin(weights >= 1.0)) if not np.all(weights >= 1.0) else len(weights)
        if not np.array_equal(weights, rtc_weights(len(weights), delay)):
            raise UsageError(
                "a server takes RTC's weights only (a prefix and its delay); this guide's weights are others"
            )
        prefix = target if target.dtype in (np.float32, np.float64) else target.astype(np.float32)
        return {"delay": delay, "prefix": np.ascontiguousarray(prefix)}


class RequestSeed(int):
    """A request's seed where a generator is expected: :class:`RemoteRuntime` sends ``initial_seed()``, so a
    robot loop seeds its requests without torch."""

    def initial_seed(self) -> int:
        return int(self)


class AsyncRobotLoop:
    """A robot's asynchronous control loop over a `fasa serve` connection (see the module).

    ``client``: an open :class:`WebsocketClientPolicy` (the caller closes it). ``period``: the robot's control
    period in seconds. ``hold``: the robot's hold action of the last action executed, for the ticks that wait for
    a chunk. ``margin``, ``delay`` and ``execution``: the executor's (:class:`fasa.executor.AsyncExecutor`).
    ``seed``: a function of a request's index since reset giving its seed (None: the server draws one).
    """

    def __init__(
        self,
        client: WebsocketClientPolicy,
        period: float,
        *,
        hold: Callable[[np.ndarray | None], np.ndarray] | None = None,
        margin: int | None = None,
        delay: int | None = None,
        execution: str = "rtc",
        seed: Callable[[int], int] | None = None,
    ) -> None:
        from fasa.executor import DEFAULT_MARGIN, AsyncExecutor

        self.runtime = RemoteRuntime(client)
        self.executor = AsyncExecutor(
            self.runtime,
            period,
            margin=DEFAULT_MARGIN if margin is None else margin,
            delay=delay,
            execution=execution,
            hold=hold,
            generator=_seeds(seed),
        )

    def warm_up(self, observation: Any, force: np.ndarray | None = None, requests: int = 2) -> float:
        """Requests that wait before the first episode, so that its plan reads a warm round trip (milliseconds)."""
        return self.executor.warm_up(observation, force, requests)

    def run_episode(
        self,
        observe: Callable[[], tuple[Any, np.ndarray | None]],
        apply: Callable[[np.ndarray], bool],
        *,
        max_ticks: int | None = None,
        seed: Callable[[int], int] | None = None,
    ) -> EpisodeStats:
        """One episode at the period: ``observe()`` gives (observation, force), ``apply(action)`` whether the episode
        is over (:func:`fasa.executor.control_loop`); the robot is reset by the caller first. ``seed``: this
        episode's seeds (None: the loop's)."""
        from fasa.executor import control_loop

        self.executor.reset(_seeds(seed))
        return control_loop(self.executor, observe, apply, max_ticks=max_ticks)

    @property
    def stats(self) -> RunStats:
        return self.executor.stats

    def close(self) -> None:
        """Stop the executor's thread (the connection stays the caller's)."""
        self.executor.close()

    def __enter__(self) -> AsyncRobotLoop:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _seeds(seed: Callable[[int], int] | None) -> Callable[[int], RequestSeed] | None:
    return None if seed is None else (lambda request: RequestSeed(seed(request)))


__all__ = [
    "AsyncRobotLoop",
    "RemoteRuntime",
    "RequestSeed",
    "ServerError",
    "ServerTimeout",
    "WebsocketClientPolicy",
    "connect",
]
