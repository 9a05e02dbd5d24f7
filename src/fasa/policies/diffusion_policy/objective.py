"""What the denoiser learns to predict, and how its predictions become an action chunk.

An objective owns the noise process: the training loss (corrupt a demonstration's action
chunk, score the denoiser's prediction) and the samplers that run the process backwards.
:class:`fasa.policies.diffusion_policy.DiffusionPolicy` only conditions and calls it, so a
new objective (flow matching, say) is a new class here and an entry in
:mod:`fasa.policies.diffusion_policy.registry`, with no branch in the policy.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch
import torch.nn.functional as F

from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.sampling import Denoiser, DiffusersSampler, make_scheduler


class Sampler(Protocol):
    """Runs the process backwards with a step count chosen per call (see :mod:`fasa.sampling`)."""

    def sample(
        self,
        denoiser: Denoiser,
        shape: tuple[int, ...],
        num_steps: int,
        *,
        condition: Any = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor: ...


class Objective(Protocol):
    """The training loss and the samplers of one generative objective."""

    timestep_dtype: torch.dtype
    """The dtype of the timesteps the denoiser is called with (a trace fixes it)."""

    def loss(self, denoiser: Denoiser, actions: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """The denoiser's loss on a batch of action chunks (B, pred_horizon, act_dim)."""
        ...

    def sampler(self, name: str) -> Sampler:
        """A sampler whose step count is chosen per call, by short name."""
        ...

    def finish(self, sample: torch.Tensor) -> torch.Tensor:
        """A sampler's output as an action chunk."""
        ...


class DDPMObjective:
    """Denoising diffusion as Diffusion Policy trains it (Ho et al.'s DDPM loss).

    The denoiser sees an action chunk noised to a random one of ``num_train_timesteps`` levels
    and predicts the noise (``prediction_type="epsilon"``) or the clean chunk (``"sample"``).
    Any diffusers scheduler with the same noise schedule samples from it (DDPM, DDIM,
    DPM-Solver++), at any step count.
    """

    timestep_dtype = torch.long

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        self.num_train_timesteps = config.num_train_timesteps
        self.beta_schedule = config.beta_schedule
        self.prediction_type = config.prediction_type
        self.clip_sample = config.clip_sample
        self._training_scheduler = None

    def scheduler(self, name: str = "ddpm"):
        """A diffusers scheduler (``ddpm``, ``ddim``, ``dpm``) on this objective's noise schedule."""
        settings = {
            "num_train_timesteps": self.num_train_timesteps,
            "beta_schedule": self.beta_schedule,
            "prediction_type": self.prediction_type,
        }
        if name != "dpm":
            settings["clip_sample"] = self.clip_sample
        elif self.clip_sample:
            # DPM-Solver has no clip_sample; dynamic thresholding with its bound fixed at 1 (the
            # quantile is clamped into [1, sample_max_value] = [1, 1]) clips x0 to [-1, 1] the same way,
            # without which its multistep extrapolation leaves the range the policy was trained in
            settings.update(thresholding=True, sample_max_value=1.0)
        return make_scheduler(name, **settings)

    def sampler(self, name: str) -> DiffusersSampler:
        return DiffusersSampler(self.scheduler(name))

    def loss(self, denoiser: Denoiser, actions: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        if self._training_scheduler is None:
            self._training_scheduler = self.scheduler("ddpm")
        # the noise is drawn before the timesteps: training's random stream depends on the order
        noise = torch.randn_like(actions)
        timesteps = torch.randint(0, self.num_train_timesteps, (actions.shape[0],), device=actions.device)
        noisy = self._training_scheduler.add_noise(actions, noise, timesteps)
        prediction = denoiser(noisy, timesteps, condition)
        target = noise if self.prediction_type == "epsilon" else actions
        return F.mse_loss(prediction, target)

    def finish(self, sample: torch.Tensor) -> torch.Tensor:
        # the controller takes actions in [-1, 1]; clip_sample keeps every sampler's output there
        return sample.clamp(-1.0, 1.0) if self.clip_sample else sample
