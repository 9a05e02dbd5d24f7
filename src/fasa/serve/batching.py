"""Continuous batching of denoising samples that run different numbers of steps.

Every sample (one action request) keeps its own schedule. Each iteration runs **one**
batched denoiser call over the samples still active, each at its own timestep, then advances
every sample by its own scheduler arithmetic; a sample leaves the batch when its schedule
ends, and samples added meanwhile join at the next iteration. So a request at 3 steps and
one at 16 share the first 3 denoiser calls, and the 16-step one never waits for a batch to
fill or drain.

The batcher only schedules lanes; the arithmetic of a step is the sampler's own, in
:mod:`fasa.sampling`, and a kernel (:mod:`fasa.serve.kernels`: DDIM's, the flow Euler step, any
other diffusers scheduler) hands it the lanes' timesteps and step counts.

A sample batched with others differs from the same sample alone only by the denoiser's
floating-point reductions over a larger batch (well within 1e-5 for the shipped U-Net).

A sample may keep a known part (``add(..., prefix=, mask=)``: an executed prefix, real-time chunking's soft mask;
:mod:`fasa.sampling.inpainting`): after the batched step its lane alone is put back toward it at the level its own
schedule reached, the sampler's forward-only inpainting, so lanes with and without a prefix share every denoiser
call and a lane alone gives the sampler's own inpainted sample.

:class:`ContinuousBatch` is the single-threaded engine (``add`` / ``iterate``);
:class:`~fasa.serve.worker.BatchWorker` runs it on a thread of its own, fed through a queue, for the server.
The lanes', the kernels' and the worker's names are importable from here too.
"""

from __future__ import annotations

from typing import Any

import torch

from fasa.sampling import Denoiser, inpainting
from fasa.serve.kernels import DDIMKernel, FlowEulerKernel, Kernel, Lane, SchedulerKernel, batching_for, kernel_for
from fasa.serve.worker import Abandoned, BatchWorker, Job, SampleRequest, SampleResult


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

    def add(
        self,
        condition: Any,
        num_steps: int,
        generator: torch.Generator | None = None,
        tag: Any = None,
        *,
        prefix: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> Lane:
        """Start a sample: draws its initial noise from ``generator`` now, joins at the next iteration.

        ``prefix`` and ``mask`` (both or neither): the known part the sample keeps and its weights, as a sampler's
        ``sample`` takes them (:func:`fasa.sampling.inpainting.inpainting`); put back at the start where the
        sampler does, and after every step.
        """
        if self.room == 0:
            raise RuntimeError(f"the batch is full ({self.max_batch} samples)")
        shape = (1, *self.sample_shape)
        if prefix is None and mask is None:
            sample, timesteps, state = self.kernel.start(shape, num_steps, generator)
            lane = Lane(sample, condition, timesteps, num_steps, generator=generator, state=state, tag=tag)
        else:
            noise, sample, timesteps, state = self.kernel.begin(shape, num_steps, generator)
            lane = Lane(sample, condition, timesteps, num_steps, generator=generator, state=state, tag=tag)
            lane.known = inpainting.inpainting(prefix, mask, noise)
            first, after = self.kernel.levels(lane)
            path = inpainting.known_path(lane.known, [first, *after] if first is not None else after, sample.dtype)
            if first is not None:
                lane.sample = inpainting.put_back(sample, lane.known, path[0])
            lane.path = path[1:] if first is not None else path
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
            if lane.known is not None:
                lane.sample = inpainting.put_back(lane.sample, lane.known, lane.path[lane.position])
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
