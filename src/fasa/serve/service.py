"""The policy side of `fasa serve`: sessions, request validation, the request pipeline, the batcher (no networking).

Each connection is one robot: it gets its own :class:`~fasa.runtime.FASARuntime` (its
controller and request count), made when it connects and dropped when it goes. A request runs
through that runtime: for a policy without ``batching()`` the whole of ``FASARuntime.act`` on one
worker thread; for one with it, :meth:`FASARuntime.begin <fasa.runtime.FASARuntime.begin>` (the
policy's encoder once, the controller's decision) and then, instead of ``policy.generate``, the
continuous batcher (:mod:`fasa.serve.batching`), where the sample is denoised together with the
other connections' samples at their own step counts; the chunk goes back to the runtime's
:class:`~fasa.request.PendingRequest`, which retries and times it as ``act`` does. All torch work
(encoder, controller, denoiser) runs on the worker's thread, so the event loop keeps accepting,
validating and answering while a batch denoises.

A request with ``seed`` draws its noise from ``torch.Generator().manual_seed(seed)``: denoised
alone it gives bit for bit the actions of ``FASARuntime.act(observation, force,
generator=torch.Generator().manual_seed(seed))`` at the same controller state; batched with
others, the same within the denoiser's floating-point reductions (1e-5). A request without
``seed`` gets a random one, which the reply names. Non-finite actions are sampled once more at
``max_steps`` from the same noise, as the runtime does.

A request with ``delay`` (and ``prefix``: asynchronous execution, :mod:`fasa.serve.protocol`) becomes a
:class:`~fasa.request.Guide` of the policy's whole window: the unbatched path passes it to ``FASARuntime.act``; the
batcher denoises it in the same batch as the requests without one, its lane inpainted toward the prefix
(:mod:`fasa.serve.batching`), for a policy whose ``inpainting(guide, device)`` gives the sampler's prefix and mask
and whose ``finish`` cuts a chunk of a given length (fasa's DiffusionPolicy); a batching policy without them runs a
guided request whole (``FASARuntime.act``) on the batcher's thread, between two iterations. Either way a guided
request alone gives ``FASARuntime.act(..., guide=...)``'s actions, bit for bit.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fasa.config import FASAConfig
from fasa.request import Guide, accepts_guide, rtc_weights
from fasa.runtime import ActionResult, FASARuntime, PendingRequest, policy_batching, policy_option
from fasa.serve.batching import BatchWorker, ContinuousBatch, SampleRequest, SampleResult, batching_for
from fasa.serve.protocol import FORCE_SHAPE, STATE_LIMIT_STD, ArraySpec, GuideSpec, Request, RequestSpec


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
    return RequestSpec(observation=observation, finite=("state",), bounds=bounds, guide=guide_spec(policy))


def guide_spec(policy: Any) -> GuideSpec | None:
    """The window a policy inpaints over (None: it cannot: its ``generate`` takes no guide, or it states no
    ``guide_horizon`` or ``action_shape``, or its window holds nothing past act_horizon)."""
    shape, window = policy_option(policy, "action_shape"), getattr(policy, "guide_horizon", None)
    if shape is None or window is None or not accepts_guide(getattr(policy, "generate", None)):
        return None
    spec = GuideSpec(act_dim=int(shape[1]), act_horizon=int(shape[0]), window=int(window))
    return spec if spec.delay_limit >= 1 else None


def request_guide(request: Request, spec: GuideSpec | None) -> Guide | None:
    """A validated request's :class:`~fasa.request.Guide`: None without ``delay`` (a request as before); the whole
    window, inpainted toward ``prefix`` with RTC's weights (its first ``delay`` frozen) where it has one."""
    if request.delay is None or spec is None:
        return None
    if request.prefix is None:
        return Guide(spec.window)
    return Guide(spec.window, request.prefix, rtc_weights(len(request.prefix), request.delay))


def _takes_length(finish: Any) -> bool:
    """Whether a batching ``finish`` takes a chunk length after the sample (DiffusionPolicy.chunk_actions does)."""
    try:
        parameters = list(inspect.signature(finish).parameters.values())
    except (TypeError, ValueError):
        return False
    positional = [p for p in parameters if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return len(positional) >= 2 or any(p.kind is p.VAR_POSITIONAL for p in parameters)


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
        self.batched_guides = (
            batching is not None and callable(getattr(policy, "inpainting", None)) and _takes_length(batching.finish)
        )
        """Guided requests join the batch, inpainted lane by lane (else they run whole on the batcher's thread)."""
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
        guide = self.spec.guide
        meta = {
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
            # asynchronous execution (fasa.serve.protocol): None where the policy cannot inpaint
            "guide_horizon": guide.window if guide is not None else None,
            "delay_limit": guide.delay_limit if guide is not None else None,
        }
        if guide is not None:
            meta["optional"]["delay"] = (
                f"int in [0, {guide.delay_limit}]: control steps from this request to its chunk; the reply then "
                f"holds {guide.window} actions from the newest observation's step"
            )
            meta["optional"]["prefix"] = {
                "shape": ["n", guide.act_dim],
                "dtype": "float32 or float64",
                "meaning": "actions for the chunk's first n indices (with delay <= n): the first delay kept, the rest "
                "pulled toward with real-time chunking's decaying weights",
            }
        return meta

    # -- one request --------------------------------------------------------------------
    def _observation(self, request: Request) -> Any:
        return self._observation_of(request.observation)

    def _observation_of(self, arrays: dict) -> Any:
        """What the policy's ``encode`` takes: the state stack, or for a camera policy the state and frames."""
        if policy_option(self.policy, "uses_images"):
            return {"state": arrays["state"], "rgb": arrays["rgb"]}
        return arrays["state"]

    def _begin(self, session: Session, request: Request) -> tuple[FASARuntime, Any, Any]:
        """On the worker's thread: the connection's runtime, reset at an episode's first request, and what its
        request passes to the runtime (the observation, and the force unless the mode ignores it)."""
        runtime = session.runtime
        if request.reset:
            runtime.reset()
        return runtime, self._observation(request), request.force if self.use_force else None

    def _prepare(self, session: Session, request: Request, seed: int, guide: Guide | None = None):
        """The batched job's first half, on the batcher's thread: ``FASARuntime.begin`` (encode once, decide), and
        a guide's prefix and mask in the sample's units (``policy.inpainting``)."""
        import torch

        def prepare() -> tuple[SampleRequest, tuple[PendingRequest, dict]]:
            runtime, observation, force = self._begin(session, request)
            pending = runtime.begin(observation, force)
            condition = pending.encoding.condition
            known = {} if guide is None else self.policy.inpainting(guide, condition.device)
            generator = torch.Generator().manual_seed(seed)
            return SampleRequest(condition, pending.steps, generator, **known), (pending, known)

        return prepare

    def _retry(self, pending: PendingRequest, seed: int, known: dict | None = None):
        """The retry's job: the same condition at ``pending.steps`` (max_steps), the first sampling's noise again
        (and the same known part)."""
        import torch

        def prepare() -> tuple[SampleRequest, dict]:
            generator = torch.Generator().manual_seed(seed)
            return SampleRequest(pending.encoding.condition, pending.steps, generator, **(known or {})), {}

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
        """One validated request through the connection's runtime: the reply map."""
        if not self.worker.alive:
            raise RuntimeError("the batching worker has stopped; restart the server")
        seed = request.seed if request.seed is not None else secrets.randbits(63)
        guide = request_guide(request, self.spec.guide)
        if self.batch is None or (guide is not None and not self.batched_guides):
            return _guided(await self._infer_alone(session, request, seed, closed, guide), request)
        received = time.perf_counter()
        first = await self._await(self.worker.submit(self._prepare(session, request, seed, guide)), closed)
        pending, known = first.context
        results = [first]
        result = pending.offer(self._finish(first.sample, guide), first.denoise_ms)
        if result is None:  # non-finite: the runtime's retry, once more at max_steps from the same noise
            again = await self._await(self.worker.submit(self._retry(pending, seed, known)), closed)
            results.append(again)
            result = pending.offer(self._finish(again.sample, guide), again.denoise_ms)
        sizes = [size for sampled in results for size in sampled.batch_sizes]
        queue_ms = sum(sampled.queue_ms for sampled in results)
        infer_ms = (time.perf_counter() - received) * 1e3 - queue_ms
        return _guided(_reply(result, seed, infer_ms, queue_ms, sizes), request)

    def _finish(self, sample: Any, guide: Guide | None) -> Any:
        """The chunk of a denoised sample: act_horizon actions, or a guide's length."""
        return self.finish(sample) if guide is None else self.finish(sample, guide.length)

    async def _infer_alone(
        self, session: Session, request: Request, seed: int, closed: asyncio.Future | None, guide: Guide | None = None
    ) -> dict:
        """One request of a policy without ``batching()``: the whole of ``FASARuntime.act`` on the worker's thread
        (encode, decide, ``generate``, the retry at max_steps), one request at a time. A guided request of a
        batching policy that cannot inpaint in the batch runs so too, on the batcher's thread (a job that does
        its work in ``prepare``)."""
        import torch

        received = time.perf_counter()

        def act() -> tuple[float, ActionResult]:
            started = time.perf_counter()
            runtime, observation, force = self._begin(session, request)
            generator = torch.Generator().manual_seed(seed)
            if guide is None:
                return started, runtime.act(observation, force, generator=generator)
            return started, runtime.act(observation, force, generator=generator, guide=guide)

        if self.batch is None:
            started, result = await self._await(self.worker.submit(act), closed)
        else:
            done = await self._await(self.worker.submit(lambda: (None, act())), closed)
            started, result = done.context
        queue_ms = (started - received) * 1e3
        infer_ms = (time.perf_counter() - received) * 1e3 - queue_ms
        return _reply(result, seed, infer_ms, queue_ms, [1] * int(result.calls))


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


def _guided(reply: dict, request: Request) -> dict:
    """``reply`` with what a guided request asked (``fasa.guide``: its delay, the prefix's length, the chunk's); a
    request without ``delay`` is left as it was, bit for bit."""
    if request.delay is not None:
        prefix = 0 if request.prefix is None else len(request.prefix)
        reply["fasa"]["guide"] = {"delay": request.delay, "prefix": prefix, "length": len(reply["actions"])}
    return reply


def _reply(result: ActionResult, seed: int, infer_ms: float, queue_ms: float, sizes: list[int]) -> dict:
    """The reply map of one request's :class:`~fasa.request.ActionResult` (the batched and the unbatched path
    alike): ``sizes`` holds the batch size of each of its denoiser calls, the retry's included."""
    decision, timing = result.decision, result.timing_ms
    return {
        "actions": np.ascontiguousarray(result.actions, dtype=np.float32),
        "fasa": {
            "steps": int(result.steps),
            "fallback": bool(decision.fallback),
            "s_min": float(decision.s_min),
            "s_max": float(decision.s_max),
            "alpha": float(decision.alpha),
            "motion_index": float(decision.motion_index),
            "delta_vision": _number(decision.delta_vision),
            "delta_force": _number(decision.delta_force),
            "s_opt": float(decision.s_opt),
            "decided_steps": int(decision.steps),
            "retried": result.retried,
            "request": result.request,
            "seed": seed,
        },
        "server_timing": {
            "infer_ms": infer_ms,
            "queue_ms": queue_ms,
            "encode_ms": timing["encode"],
            "controller_ms": timing["controller"],
            "denoise_ms": timing["denoise"] + timing["retry"],
            "batch_mean": float(np.mean(sizes)) if sizes else math.nan,
            "batch_max": max(sizes, default=0),
            "denoiser_calls": len(sizes),
        },
    }


__all__ = ["PolicyService", "SerialWorker", "Session", "guide_spec", "request_guide", "request_spec"]
