"""DDIM (Song et al., eta = 0): its timesteps for N steps, and one step for samples at their own timesteps.

The step is diffusers' ``DDIMScheduler.step`` operation for operation, on coefficients that hold
one value per sample instead of one per call, computed on the CPU as diffusers computes them.
Called with one timestep and one step count (a per-request sampler), they are 0-d CPU tensors
that combine with the sample as diffusers' do, so the result is diffusers' bit for bit. Called
with one timestep and one step count per lane (the server's continuous batcher, where a request
at 3 steps shares the denoiser call of one at 16), each lane's coefficients broadcast over its
own sample: elementwise the same operations on the same values, so each lane gets bit for bit
what diffusers gives it alone (tests/unit/test_sampling.py checks both against diffusers).

The schedule itself is diffusers' (``DDIMScheduler.set_timesteps``, every ``timestep_spacing``),
checked by :func:`fasa.sampling.schedule.set_timesteps`. Dynamic thresholding is not here: a
thresholded DDIM runs diffusers' own scheduler (see :class:`fasa.sampling.DiffusersSampler`).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch

from fasa.sampling.schedule import check_steps, set_timesteps

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


class DDIMStep(NamedTuple):
    """What one DDIM step gives, as diffusers' ``DDIMSchedulerOutput`` names it."""

    prev_sample: torch.Tensor
    """The sample at the next (less noisy) timestep."""
    pred_original_sample: torch.Tensor
    """The clean sample (x0) the model output implies, after clipping (the denoiser-consistency probe reads it)."""


def handles(scheduler_class: type, scheduler_config: Mapping) -> bool:
    """Whether :class:`DDIM` computes what a ``scheduler_class`` built from ``scheduler_config`` does."""
    from diffusers import DDIMScheduler

    return scheduler_class is DDIMScheduler and not scheduler_config.get("thresholding")


class DDIM:
    """DDIM on one noise schedule (a ``DDIMScheduler`` config): stateless, so any thread may step with it."""

    def __init__(self, scheduler_config: Mapping) -> None:
        from diffusers import DDIMScheduler

        template = DDIMScheduler.from_config(dict(scheduler_config))
        self.config = template.config
        if self.config.thresholding:
            raise ValueError("DDIM does not implement dynamic thresholding; diffusers' DDIMScheduler does")
        if self.config.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"unknown prediction_type {self.config.prediction_type!r}; one of {PREDICTION_TYPES}")
        self.alphas_cumprod = template.alphas_cumprod
        self.final_alpha_cumprod = template.final_alpha_cumprod.to(self.alphas_cumprod.dtype)
        self.init_noise_sigma = template.init_noise_sigma
        self._template = template
        self._timesteps: dict[int, list[int]] = {}
        self._lock = threading.Lock()

    @property
    def max_steps(self) -> int:
        return int(self.config.num_train_timesteps)

    def timesteps(self, num_steps: int) -> list[int]:
        """The timesteps of an ``num_steps``-step run, noisiest first (``DDIMScheduler.set_timesteps``')."""
        check_steps(num_steps, maximum=self.max_steps)  # before the cache, where 2.0 or True would find 2 or 1
        with self._lock:
            if num_steps not in self._timesteps:
                scheduler = type(self._template).from_config(self.config)
                self._timesteps[num_steps] = set_timesteps(scheduler, num_steps)
            return self._timesteps[num_steps]

    def alphas(
        self, timestep: int | Sequence[int], num_steps: int | Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """alpha_prod at ``timestep`` and at the timestep a ``num_steps`` run goes to next (0-d, or one per lane).

        The next timestep is ``timestep - num_train_timesteps // num_steps`` as in diffusers; below 0
        (the last step) its alpha is the final one (``set_alpha_to_one``).
        """
        where = self.alphas_cumprod.device
        t = torch.as_tensor(timestep, dtype=torch.long, device=where)
        prev_t = t - self.max_steps // torch.as_tensor(num_steps, dtype=torch.long, device=where)
        alpha_prod_t = self.alphas_cumprod[t]
        alpha_prod_t_prev = torch.where(prev_t >= 0, self.alphas_cumprod[prev_t.clamp(min=0)], self.final_alpha_cumprod)
        return alpha_prod_t, alpha_prod_t_prev

    def step(
        self,
        model_output: torch.Tensor,
        timestep: int | Sequence[int],
        sample: torch.Tensor,
        num_steps: int | Sequence[int],
    ) -> DDIMStep:
        """One DDIM step from ``sample`` at ``timestep`` of a ``num_steps``-step run.

        ``timestep`` and ``num_steps`` are ints for a batch that shares them, or one per sample
        (the first dimension of ``sample``) for lanes at their own timesteps and step counts.
        """
        cfg = self.config
        alpha_prod_t, alpha_prod_t_prev = self.alphas(timestep, num_steps)
        beta_prod_t = 1 - alpha_prod_t
        # eta = 0: diffusers still computes sigma_t = 0 * sqrt(variance) and subtracts its square
        # (a NaN variance turns the step NaN there too); kept, so that the arithmetic is the same
        beta_prod_t_prev = 1 - alpha_prod_t_prev
        variance = (beta_prod_t_prev / beta_prod_t) * (1 - alpha_prod_t / alpha_prod_t_prev)
        std_dev_t = 0.0 * variance ** (0.5)
        # diffusers' coefficients, computed where diffusers computes them (on the CPU); one per lane
        # is moved to the sample's device only to broadcast over that lane's sample
        sqrt_alpha, sqrt_beta = self._lanes(alpha_prod_t ** (0.5), sample), self._lanes(beta_prod_t ** (0.5), sample)
        sqrt_alpha_prev = self._lanes(alpha_prod_t_prev ** (0.5), sample)
        direction = self._lanes((1 - alpha_prod_t_prev - std_dev_t**2) ** (0.5), sample)
        if cfg.prediction_type == "epsilon":
            pred_original_sample = (sample - sqrt_beta * model_output) / sqrt_alpha
            pred_epsilon = model_output
        elif cfg.prediction_type == "sample":
            pred_original_sample = model_output
            pred_epsilon = (sample - sqrt_alpha * pred_original_sample) / sqrt_beta
        else:  # v_prediction
            pred_original_sample = sqrt_alpha * sample - sqrt_beta * model_output
            pred_epsilon = sqrt_alpha * model_output + sqrt_beta * sample
        if cfg.clip_sample:
            pred_original_sample = pred_original_sample.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
        prev_sample = sqrt_alpha_prev * pred_original_sample + direction * pred_epsilon
        return DDIMStep(prev_sample, pred_original_sample)

    @staticmethod
    def _lanes(coefficient: torch.Tensor, sample: torch.Tensor) -> torch.Tensor:
        """A 0-d coefficient as it is (a CPU scalar combines with a sample on any device, as in diffusers);
        one per lane as (lanes, 1, ..., 1) on the sample's device."""
        if coefficient.ndim == 0:
            return coefficient
        lanes = (sample.shape[0],) + (1,) * (sample.ndim - 1)
        return coefficient.expand(sample.shape[0]).reshape(lanes).to(sample.device)


__all__ = ["DDIM", "DDIMStep", "PREDICTION_TYPES", "handles"]
