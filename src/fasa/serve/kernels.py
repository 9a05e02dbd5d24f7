"""The scheduler arithmetic of the continuous batcher (:mod:`fasa.serve.batching`): one kernel per sampler,
stepping a batch of lanes each at its own timestep and step count.

The arithmetic of a step is the sampler's own, in :mod:`fasa.sampling`; a kernel hands it the lanes'
timesteps and step counts:

* :class:`DDIMKernel`: :mod:`fasa.sampling.ddim`'s step (diffusers' ``DDIMScheduler.step``,
  eta = 0), vectorised over lanes at different timesteps and step counts, the step that
  ``DiffusersSampler`` takes, so a sample alone gives bit for bit what it gives;
* :class:`FlowEulerKernel`: :mod:`fasa.sampling.euler`'s step (``FlowMatchingSampler``'s),
  each lane with its own ``dt`` and time;
* :class:`SchedulerKernel`: any other diffusers scheduler (DPM-Solver++'s multistep history,
  DDPM's variance noise): each sample gets a private scheduler instance that steps its slice
  of the batched model output, so even these share the denoiser call.

Step counts and schedules are checked by :mod:`fasa.sampling.schedule`, as the samplers check them. A lane
(:class:`Lane`, one sample in flight) is defined here, below the batcher and its worker that both hold lanes.

A lane may carry a known part to inpaint (an executed prefix, :mod:`fasa.sampling.inpainting`): each kernel names
the levels its sample passes through (:meth:`DDIMKernel.levels`), where the batcher puts the known part back, at the
start and after every step, as the sampler alone does; lanes without one are stepped as before, bit for bit, so a
batch mixes both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from fasa.sampling import Denoiser, euler, initial_noise, inpainting
from fasa.sampling.ddim import DDIM
from fasa.sampling.inpainting import Inpainting
from fasa.sampling.schedule import set_timesteps

Level = tuple[Any, Any]
"""``(a, s)``: where a sample ``a * y + s * eps`` lies (:mod:`fasa.sampling.inpainting`)."""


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
    known: Inpainting | None = None
    """The known part this sample keeps (None: none, the lane steps as without inpainting)."""
    path: torch.Tensor | None = None
    """The known part at every level the sample reaches after a step (:func:`fasa.sampling.inpainting.known_path`),
    one row per step."""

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

    def begin(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        """(the drawn noise, the initial sample, schedule, per-lane state): :meth:`start` with the noise before
        any scaling, which an inpainted lane noises its known part with."""
        ...

    def levels(self, lane: Lane) -> tuple[Level | None, list[Level]]:
        """Where a lane's sample lies at its start (None: the known part lies there already, as a flow's noise)
        and after each of its steps."""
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
        return self.begin(shape, num_steps, generator)[1:]

    def begin(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        timesteps = self.schedule(num_steps)
        noise = initial_noise(shape, generator)
        return noise, noise * self.ddim.init_noise_sigma, timesteps, None

    def levels(self, lane: Lane) -> tuple[Level | None, list[Level]]:
        """DiffusersSampler's DDIM levels: alpha_bar at the first timestep, then at each step's previous one."""
        first = self.ddim.alphas_cumprod[lane.timesteps[0]]
        after = [self.ddim.alphas(t, lane.num_steps)[1] for t in lane.timesteps]
        return inpainting.diffusion_level(first), [inpainting.diffusion_level(a) for a in after]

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
        return self.begin(shape, num_steps, generator)[1:]

    def begin(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        timesteps = euler.timesteps(num_steps)
        noise = initial_noise(shape, generator)
        return noise, noise, timesteps, None

    def levels(self, lane: Lane) -> tuple[Level | None, list[Level]]:
        """FlowMatchingSampler's: none at the start (the noise itself), then each step's next time, 0 last."""
        return None, [inpainting.flow_level(t) for t in [*lane.timesteps[1:], 0.0]]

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
        return self.begin(shape, num_steps, generator)[1:]

    def begin(self, shape: tuple[int, ...], num_steps: int, generator: torch.Generator | None) -> tuple:
        scheduler = self.scheduler_class.from_config(self.scheduler_config)
        set_timesteps(scheduler, num_steps)
        noise = initial_noise(shape, generator)
        return noise, noise * scheduler.init_noise_sigma, list(scheduler.timesteps), scheduler

    def levels(self, lane: Lane) -> tuple[Level | None, list[Level]]:
        """The levels DiffusersSampler reads of the same scheduler (DPM-Solver++'s sigmas, DDPM's alphas), from the
        lane's own instance before its first step."""
        from fasa.sampling.samplers import _SchedulerRun  # the sampler's own reading, so the two cannot drift

        levels = _SchedulerRun(lane.state).levels()
        return levels[0], levels[1:]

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


__all__ = ["DDIMKernel", "FlowEulerKernel", "Kernel", "SchedulerKernel", "batching_for", "kernel_for"]
