"""Continuous batching of denoising samples that run different numbers of steps.

Every sample (one action request) keeps its own schedule. Each iteration runs **one**
batched denoiser call over the samples still active, each at its own timestep, then advances
every sample by its own scheduler arithmetic; a sample leaves the batch when its schedule
ends, and samples added meanwhile join at the next iteration. So a request at 3 steps and
one at 16 share the first 3 denoiser calls, and the 16-step one never waits for a batch to
fill or drain.

The batcher only schedules lanes; the arithmetic of a step is the sampler's own, in
:mod:`fasa.sampling`, and a kernel hands it the lanes' timesteps and step counts:

* :class:`DDIMKernel`: :mod:`fasa.sampling.ddim`'s step (diffusers' ``DDIMScheduler.step``,
  eta = 0), vectorised over lanes at different timesteps and step counts, the step that
  ``DiffusersSampler`` takes, so a sample alone gives bit for bit what it gives;
* :class:`FlowEulerKernel`: :mod:`fasa.sampling.euler`'s step (``FlowMatchingSampler``'s),
  each lane with its own ``dt`` and time;
* :class:`SchedulerKernel`: any other diffusers scheduler (DPM-Solver++'s multistep history,
  DDPM's variance noise): each sample gets a private scheduler instance that steps its slice
  of the batched model output, so even these share the denoiser call.

Step counts and schedules are checked by :mod:`fasa.sampling.schedule`, as the samplers check them.

A sample batched with others differs from the same sample alone only by the denoiser's
floating-point reductions over a larger batch (well within 1e-5 for the shipped U-Net).

:class:`ContinuousBatch` is the single-threaded engine (``add`` / ``iterate``);
:class:`BatchWorker` runs it on a thread of its own, fed through a queue, for the server.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from fasa.sampling import Denoiser, euler, initial_noise
from fasa.sampling.ddim import DDIM
from fasa.sampling.schedule import set_timesteps


@dataclass(eq=False)
class Lane:
    """One sample in flight: its state, its schedule and how far along it is."""

    sample: torch.Tensor
    """The current noisy sample (1, *sample_shape)."""
    condition: Any
    """The denoiser's condition for this sample (a (1, ...) tensor)."""
    timesteps: list
    """The schedule: the timestep (or flow time) of each of its denoiser calls."""
    num_steps: int
    generator: torch.Generator | None = None
    state: Any = None
    """A kernel's private per-sample state (SchedulerKernel: the sample's own scheduler)."""
    position: int = 0
    """Denoiser calls done so far."""
    tag: Any = None
    """The caller's handle (the server's job)."""
    cancelled: bool = False
    """Set (from any thread) to drop the sample at the next iteration."""
    batch_sizes: list[int] = field(default_factory=list)
    """The batch size of every denoiser call this sample took part in."""

    @property
    def done(self) -> bool:
        return self.position >= self.num_steps

    @property
    def timestep(self) -> Any:
        return self.timesteps[self.position]


class Kernel(Protocol):
    """The scheduler arithmetic of one sampler, for a batch of lanes at their own timesteps."""

    timestep_dtype: torch.dtype

    def start(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        """(initial noise, schedule, per-lane state) of a new sample; draws the noise from ``generator``."""
        ...

    def model_input(self, lanes: list[Lane], samples: torch.Tensor) -> torch.Tensor:
        """The denoiser's input for the stacked ``samples`` of ``lanes``."""
        ...

    def step(self, lanes: list[Lane], samples: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
        """The stacked next samples after one step of each lane at its own timestep."""
        ...


class DDIMKernel:
    """DDIM's step (:mod:`fasa.sampling.ddim`, diffusers' arithmetic) for lanes at their own timesteps.

    A lane's schedule is ``DDIM.timesteps`` of its step count; every iteration hands each lane's
    timestep and step count to the one vectorised step, so a sample alone reproduces
    ``DiffusersSampler`` exactly.
    """

    timestep_dtype = torch.long

    def __init__(self, scheduler_config: dict | DDIM) -> None:
        self.ddim = scheduler_config if isinstance(scheduler_config, DDIM) else DDIM(scheduler_config)

    def schedule(self, num_steps: int) -> list[int]:
        """The timesteps of a ``num_steps`` lane (checked)."""
        return self.ddim.timesteps(num_steps)

    def start(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        timesteps = self.schedule(num_steps)
        return initial_noise(shape, generator) * self.ddim.init_noise_sigma, timesteps, None

    def model_input(self, lanes: list[Lane], samples: torch.Tensor) -> torch.Tensor:
        return samples  # DDIMScheduler.scale_model_input is the identity

    def step(self, lanes: list[Lane], samples: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
        timesteps, steps = [lane.timestep for lane in lanes], [lane.num_steps for lane in lanes]
        return self.ddim.step(output, timesteps, samples, steps).prev_sample


class FlowEulerKernel:
    """The Euler step of :mod:`fasa.sampling.euler` (FlowMatchingSampler's), each lane with its own ``dt``."""

    def __init__(self, timestep_dtype: torch.dtype = torch.float32) -> None:
        self.timestep_dtype = timestep_dtype

    def start(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        timesteps = euler.timesteps(num_steps)
        return initial_noise(shape, generator), timesteps, None

    def model_input(self, lanes: list[Lane], samples: torch.Tensor) -> torch.Tensor:
        return samples

    def step(self, lanes: list[Lane], samples: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
        return euler.step(samples, output, [lane.num_steps for lane in lanes])


class SchedulerKernel:
    """Any diffusers scheduler, one private instance per sample (DPM-Solver++, DDPM, thresholded DDIM).

    Each sample's scheduler keeps its own multistep history and draws its own variance noise from
    the sample's generator, exactly as a call of ``DiffusersSampler`` alone; only the denoiser
    call is shared with the rest of the batch.
    """

    timestep_dtype = torch.long

    def __init__(self, scheduler_class: type, scheduler_config: dict) -> None:
        self.scheduler_class = scheduler_class
        self.scheduler_config = dict(scheduler_config)

    def start(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        scheduler = self.scheduler_class.from_config(self.scheduler_config)
        set_timesteps(scheduler, num_steps)
        return initial_noise(shape, generator) * scheduler.init_noise_sigma, list(scheduler.timesteps), scheduler

    def model_input(self, lanes: list[Lane], samples: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [lane.state.scale_model_input(samples[i : i + 1], lane.timestep) for i, lane in enumerate(lanes)]
        )

    def step(self, lanes: list[Lane], samples: torch.Tensor, output: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [
                lane.state.step(
                    output[i : i + 1], lane.timestep, samples[i : i + 1], generator=lane.generator
                ).prev_sample
                for i, lane in enumerate(lanes)
            ]
        )


def kernel_for(sampler: Any, timestep_dtype: torch.dtype | None = None) -> Kernel:
    """The kernel that batches what ``sampler`` (a DiffusersSampler or FlowMatchingSampler) computes.

    ``timestep_dtype``: what the denoiser takes its timesteps as (a policy objective's
    ``timestep_dtype``); default the kernel's own (long for diffusers, float32 for flow).
    """
    from fasa.sampling import DiffusersSampler, FlowMatchingSampler

    if isinstance(sampler, FlowMatchingSampler):
        return FlowEulerKernel(timestep_dtype or torch.float32)
    if isinstance(sampler, DiffusersSampler):
        if sampler.ddim is not None:
            kernel = DDIMKernel(sampler.ddim)
        else:
            kernel = SchedulerKernel(sampler.scheduler_class, sampler.scheduler_config)
        if timestep_dtype is not None:
            kernel.timestep_dtype = timestep_dtype
        return kernel
    raise TypeError(f"no batching kernel for {type(sampler).__name__}")


def batching_for(
    sampler: Any, denoiser: Denoiser, timestep_dtype: torch.dtype | None = None
) -> tuple[Kernel, Denoiser]:
    """The kernel for ``sampler`` and the function it calls, from the policy's denoiser.

    A sampler that wraps an integrator around a transform of the denoiser (an ``integrator``
    attribute, a FlowMatchingSampler, and ``velocity(denoiser) -> velocity field``, as a flow
    objective's time-scaling sampler does) is batched as its integrator over the transformed
    denoiser.
    """
    integrator, velocity = getattr(sampler, "integrator", None), getattr(sampler, "velocity", None)
    if integrator is not None and callable(velocity):
        return kernel_for(integrator, timestep_dtype), velocity(denoiser)
    return kernel_for(sampler, timestep_dtype), denoiser


def use_engine(batch: ContinuousBatch, policy: Any, engine: str, device: str = "cpu") -> None:
    """Point ``batch`` at ``policy``'s denoiser under engine ``engine`` (see :mod:`fasa.sampling.engines`).

    For a batch that has not started: the batched calls then go through the engine, and ``auto``
    measures each batch size bucket on its first call there (a server's warm-up makes those calls).
    """
    if batch.lanes:
        raise RuntimeError("use_engine() on a batch with samples in flight")
    from fasa.runtime import policy_batching

    policy.use_engine(engine, device)
    batching = policy_batching(policy)  # what the policy batches with now that the engine changed
    if batching is None:
        raise TypeError(f"{type(policy).__name__} offers no batching(): the batcher cannot run it")
    _, batch.denoiser = batching_for(batching.sampler, batching.denoiser, batching.timestep_dtype)


def _plain(timestep: Any) -> Any:
    # a diffusers schedule holds 0-d tensors; torch.tensor builds a batch of timesteps from plain numbers
    return timestep.item() if isinstance(timestep, torch.Tensor) else timestep


class ContinuousBatch:
    """The engine: lanes join with :meth:`add`, :meth:`iterate` runs one batched denoiser call.

    ``denoiser(samples (B, *sample_shape), timesteps (B,), conditions (B, ...))`` is called with
    one timestep per sample. Not thread-safe: :class:`BatchWorker` owns one on its thread.
    """

    def __init__(
        self, denoiser: Denoiser, kernel: Kernel, sample_shape: tuple[int, ...], max_batch: int | None = None
    ) -> None:
        if max_batch is not None and max_batch < 1:
            raise ValueError(f"max_batch must be >= 1 or None, got {max_batch}")
        self.denoiser = denoiser
        self.kernel = kernel
        self.sample_shape = tuple(sample_shape)
        self.max_batch = max_batch
        self.lanes: list[Lane] = []
        self.calls = 0
        """Denoiser calls so far."""

    @property
    def room(self) -> int | None:
        """How many more lanes may join now (None: no limit)."""
        return None if self.max_batch is None else self.max_batch - len(self.lanes)

    def add(self, condition: Any, num_steps: int, generator: torch.Generator | None = None, tag: Any = None) -> Lane:
        """Start a sample: draws its initial noise from ``generator`` now, joins at the next iteration."""
        if self.room == 0:
            raise RuntimeError(f"the batch is full ({self.max_batch} samples)")
        noise, timesteps, state = self.kernel.start((1, *self.sample_shape), num_steps, generator)
        lane = Lane(noise, condition, timesteps, num_steps, generator=generator, state=state, tag=tag)
        self.lanes.append(lane)
        return lane

    def drop_cancelled(self) -> list[Lane]:
        """Remove the lanes marked cancelled; returns them."""
        dropped = [lane for lane in self.lanes if lane.cancelled]
        if dropped:
            self.lanes = [lane for lane in self.lanes if not lane.cancelled]
        return dropped

    @torch.inference_mode()
    def iterate(self) -> list[Lane]:
        """One denoiser call over every active lane, each at its own timestep; returns the lanes that finished."""
        lanes = self.lanes
        if not lanes:
            return []
        samples = torch.cat([lane.sample for lane in lanes])
        timesteps = torch.tensor([_plain(lane.timestep) for lane in lanes], dtype=self.kernel.timestep_dtype)
        conditions = torch.cat([lane.condition for lane in lanes])
        output = self.denoiser(self.kernel.model_input(lanes, samples), timesteps, conditions)
        stepped = self.kernel.step(lanes, samples, output)
        self.calls += 1
        finished, active = [], []
        for i, lane in enumerate(lanes):
            lane.sample = stepped[i : i + 1]
            lane.position += 1
            lane.batch_sizes.append(len(lanes))
            (finished if lane.done else active).append(lane)
        self.lanes = active
        return finished

    def run(self, requests: list[tuple[Any, int, torch.Generator | None]]) -> list[torch.Tensor]:
        """Denoise ``(condition, num_steps, generator)`` requests that all arrive together; samples in order."""
        lanes = [
            self.add(condition, steps, generator, tag=i) for i, (condition, steps, generator) in enumerate(requests)
        ]
        while self.lanes:
            self.iterate()
        return [lane.sample for lane in lanes]


@dataclass
class SampleRequest:
    """What a job's ``prepare`` returns: the sample to denoise."""

    condition: Any
    num_steps: int
    generator: torch.Generator | None = None


@dataclass
class SampleResult:
    """A finished job: the denoised sample and what it went through."""

    sample: torch.Tensor
    context: Any
    """Whatever ``prepare`` returned beside the SampleRequest."""
    queue_ms: float
    """From submit to the start of ``prepare`` (waiting for room in the batch)."""
    prepare_ms: float
    denoise_ms: float
    """From joining the batch to leaving it."""
    batch_sizes: list[int]


@dataclass(eq=False)
class Job:
    prepare: Callable[[], tuple[SampleRequest, Any]]
    future: Future
    submitted: float
    lane: Lane | None = None
    abandoned: bool = False
    timing: tuple = ()
    """(prepare started, prepare ended, context), set on admission."""

    def abandon(self) -> None:
        """The caller no longer wants the result: the sample leaves the batch at the next iteration."""
        self.abandoned = True
        if self.lane is not None:
            self.lane.cancelled = True
        self.future.cancel()


class Abandoned(Exception):
    """The job was abandoned before it finished."""


class BatchWorker:
    """Runs a :class:`ContinuousBatch` on its own thread; jobs arrive through :meth:`submit`.

    A job's ``prepare`` (the policy's encoder and the FASA controller, in the server) runs on
    the worker thread when the job is admitted, so that all torch work stays on one thread. Jobs
    are admitted in arrival order while the batch has room, before every iteration: a job that
    arrives while others are being denoised joins at the next denoiser call.
    """

    def __init__(self, batch: ContinuousBatch, name: str = "fasa-batcher") -> None:
        self.batch = batch
        self._queue: queue.Queue[Job | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._stopping = False
        self._thread.start()

    def submit(self, prepare: Callable[[], tuple[SampleRequest, Any]]) -> Job:
        """Queue a job; its ``future`` gets a :class:`SampleResult` or the exception ``prepare`` or the batch raised."""
        if self._stopping:
            raise RuntimeError("the batch worker is stopped")
        job = Job(prepare=prepare, future=Future(), submitted=time.perf_counter())
        self._queue.put(job)
        return job

    def pending(self) -> int:
        """Jobs waiting to be admitted."""
        return self._queue.qsize()

    @property
    def alive(self) -> bool:
        """Whether the worker takes jobs: its thread runs and it was not closed (a health check reads it)."""
        return self._thread.is_alive() and not self._stopping

    def close(self, timeout: float = 10.0) -> None:
        """Stop after the samples in flight; jobs still queued fail."""
        self._stopping = True
        self._queue.put(None)
        self._thread.join(timeout)

    def _admit(self, job: Job) -> None:
        if job.abandoned or not job.future.set_running_or_notify_cancel():
            return
        started = time.perf_counter()
        try:
            request, context = job.prepare()
            prepared = time.perf_counter()
            job.lane = self.batch.add(request.condition, request.num_steps, request.generator, tag=job)
        except BaseException as error:  # a bad request fails alone; the batch goes on
            job.future.set_exception(error)
            return
        job.lane.cancelled = job.abandoned
        job.timing = (started, prepared, context)

    def _run(self) -> None:
        stop = False
        while True:
            # admit: block for work when nothing is in flight, otherwise take only what is already queued
            while not stop and (self.batch.room is None or self.batch.room > 0):
                try:
                    job = self._queue.get(block=not self.batch.lanes)
                except queue.Empty:
                    break
                if job is None:
                    stop = True
                    break
                self._admit(job)
            for lane in self.batch.drop_cancelled():
                if not lane.tag.future.done():
                    lane.tag.future.set_exception(Abandoned())
            if not self.batch.lanes:
                if stop:
                    break
                continue
            try:
                finished = self.batch.iterate()
            except BaseException as error:  # the denoiser failed: every sample in the batch fails with it
                for lane in self.batch.lanes:
                    if not lane.tag.future.done():
                        lane.tag.future.set_exception(error)
                self.batch.lanes = []
                continue
            now = time.perf_counter()
            for lane in finished:
                job: Job = lane.tag
                started, prepared, context = job.timing
                if job.future.done():
                    continue
                job.future.set_result(
                    SampleResult(
                        sample=lane.sample,
                        context=context,
                        queue_ms=(started - job.submitted) * 1e3,
                        prepare_ms=(prepared - started) * 1e3,
                        denoise_ms=(now - prepared) * 1e3,
                        batch_sizes=lane.batch_sizes,
                    )
                )
        # stopped: whatever is still queued fails
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            if job is not None and job.future.set_running_or_notify_cancel():
                job.future.set_exception(RuntimeError("the batch worker stopped"))


__all__ = [
    "Abandoned",
    "BatchWorker",
    "ContinuousBatch",
    "DDIMKernel",
    "FlowEulerKernel",
    "Job",
    "Kernel",
    "Lane",
    "SampleRequest",
    "SampleResult",
    "SchedulerKernel",
    "batching_for",
    "kernel_for",
    "use_engine",
]
