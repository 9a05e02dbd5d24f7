"""Samplers whose step count is chosen per call.

A policy's denoising loop normally fixes K steps when the scheduler is built. FASA picks a
new count for every action request, so a sampler here takes ``num_steps`` on each call:

* :class:`DiffusersSampler` runs a real diffusers scheduler (DDPM, DDIM, DPM-Solver++)
  for an epsilon- or sample-predicting denoiser;
* :class:`FlowMatchingSampler` integrates a flow-matching velocity field with Euler steps.

diffusers schedulers are stateful (``set_timesteps`` rewrites their timesteps, DPM-Solver
keeps a history of model outputs), so a sampler never shares one scheduler between
callers: each thread gets its own instance, rebuilt from the saved config, and every call
starts with ``set_timesteps``. Calls on one thread are sequential, so that is enough.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import torch

Denoiser = Callable[[torch.Tensor, torch.Tensor, Any], torch.Tensor]
"""``denoiser(noisy_sample, timestep, condition) -> model output`` (epsilon, sample or velocity)."""

SCHEDULER_NAMES = ("ddpm", "ddim", "dpm")


def make_scheduler(name: str, **config: Any):
    """A diffusers scheduler by short name: ``ddpm``, ``ddim`` or ``dpm`` (DPM-Solver++ multistep)."""
    from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

    classes = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler, "dpm": DPMSolverMultistepScheduler}
    if name not in classes:
        raise ValueError(f"unknown scheduler {name!r}; choose one of {SCHEDULER_NAMES}")
    if name == "dpm":
        # diffusers' default "linspace" spacing repeats a timestep at some step counts (e.g.
        # 100 of 100), and DPM-Solver divides by the zero step between them; "trailing" never repeats.
        config.setdefault("timestep_spacing", "trailing")
    return classes[name](**config)


def _check_steps(num_steps: int) -> None:
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be an int >= 1, got {num_steps=!r}")


class DiffusersSampler:
    """Runs a diffusers scheduler's reverse process with a step count chosen per call.

    ``scheduler`` is a built diffusers scheduler whose config (train timesteps, beta
    schedule, ``prediction_type``, clipping) is the policy's; it is used only as a template.
    """

    def __init__(self, scheduler) -> None:
        if not hasattr(scheduler, "set_timesteps") or not hasattr(scheduler, "config"):
            raise TypeError(f"DiffusersSampler needs a diffusers scheduler, got {type(scheduler).__name__}")
        self.scheduler_class = type(scheduler)
        self.scheduler_config = dict(scheduler.config)
        self._local = threading.local()

    @property
    def max_steps(self) -> int:
        return int(self.scheduler_config["num_train_timesteps"])

    def scheduler(self):
        """This thread's private scheduler instance."""
        scheduler = getattr(self._local, "scheduler", None)
        if scheduler is None:
            scheduler = self.scheduler_class.from_config(self.scheduler_config)
            self._local.scheduler = scheduler
        return scheduler

    @torch.no_grad()
    def sample(
        self,
        denoiser: Denoiser,
        shape: tuple[int, ...],
        num_steps: int,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Draw one batch of samples with exactly ``num_steps`` denoiser calls."""
        _check_steps(num_steps)
        if num_steps > self.max_steps:
            raise ValueError(f"num_steps={num_steps} exceeds the scheduler's {self.max_steps} train timesteps")
        scheduler = self.scheduler()
        scheduler.set_timesteps(num_steps, device=device)
        timesteps = scheduler.timesteps.tolist()
        if len(set(timesteps)) != len(timesteps):
            raise ValueError(
                f"{self.scheduler_class.__name__} repeats timesteps at num_steps={num_steps} "
                f"(timestep_spacing={self.scheduler_config.get('timestep_spacing')!r}); use 'trailing'"
            )
        sample = torch.randn(shape, generator=generator, device=device, dtype=dtype) * scheduler.init_noise_sigma
        for timestep in scheduler.timesteps:
            model_input = scheduler.scale_model_input(sample, timestep)
            model_output = denoiser(model_input, timestep, condition)
            sample = scheduler.step(model_output, timestep, sample, generator=generator).prev_sample
        return sample


class FlowMatchingSampler:
    """Euler integration of a flow-matching velocity field with ``num_steps`` per call.

    Convention (as in pi0 / openpi): x_t = t * noise + (1 - t) * actions, the model predicts
    v = noise - actions, and sampling integrates from t = 1 (noise) to t = 0 (actions).
    """

    @torch.no_grad()
    def sample(
        self,
        velocity: Denoiser,
        shape: tuple[int, ...],
        num_steps: int,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        _check_steps(num_steps)
        sample = torch.randn(shape, generator=generator, device=device, dtype=dtype)
        dt = -1.0 / num_steps
        for i in range(num_steps):
            t = torch.full((shape[0],), 1.0 + i * dt, device=device, dtype=dtype)
            sample = sample + dt * velocity(sample, t, condition)
        return sample
