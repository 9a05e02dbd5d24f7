"""What the denoiser learns to predict, and how its predictions become an action chunk.

An objective owns the noise process: the training loss (corrupt a demonstration's action
chunk, score the denoiser's prediction) and the samplers that run the process backwards.
:class:`fasa.policies.diffusion_policy.DiffusionPolicy` only conditions and calls it, so a
new objective is a class here and an entry in :mod:`fasa.policies.diffusion_policy.registry`
(and, for the command line's checks, in
:data:`~fasa.policies.diffusion_policy.configuration.OBJECTIVE_KINDS`), with no branch in the policy.

* :class:`DDPMObjective`: denoising diffusion (Diffusion Policy; RDT with ``prediction_type="sample"``);
* :class:`FlowMatchingObjective`: flow matching (pi0, Evo-1), integrated by
  :class:`fasa.sampling.FlowMatchingSampler`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch
import torch.nn.functional as F

from fasa.policies.diffusion_policy.configuration import OBJECTIVE_KINDS, DiffusionPolicyConfig
from fasa.sampling import Denoiser, DiffusersSampler, FlowMatchingSampler, make_scheduler

FLOW_TIME_SCALE = 1000.0
"""A flow time t in [0, 1] reaches the denoiser as ``t * FLOW_TIME_SCALE``: the range of
diffusion timesteps that the sinusoidal step embedding resolves (at t itself its slowest
frequencies barely turn), as diffusers' flow-matching schedulers hand out ``sigma * 1000``."""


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
    samplers: tuple[str, ...]
    """The names :meth:`sampler` takes."""
    max_steps: int | None
    """The most steps a sampler may take (None: any number)."""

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
    samplers = OBJECTIVE_KINDS["ddpm"].samplers

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        self.num_train_timesteps = self.max_steps = config.num_train_timesteps
        self.beta_schedule = config.beta_schedule
        self.prediction_type = config.prediction_type
        self.clip_sample = config.clip_sample
        self._training_scheduler = None

    def scheduler(self, name: str = "ddpm"):
        """A diffusers scheduler (``ddpm``, ``ddim``, ``dpm``) on this objective's noise schedule."""
        _check_sampler(self, name, "ddpm")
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
        return clip_actions(sample, self.clip_sample)


class FlowMatchingObjective:
    """Flow matching as pi0 trains it, with :class:`fasa.sampling.FlowMatchingSampler`'s convention.

    An action chunk is mixed with noise at a time t in [0, 1], ``x_t = t * noise + (1 - t) *
    actions``, and the denoiser predicts the velocity ``noise - actions`` (the path's derivative
    in t); sampling integrates it from t = 1 (noise) to t = 0 with Euler steps. Training times are
    pi0's, ``t = 0.001 + 0.999 * Beta(alpha, 1)`` with alpha = 1.5 weighting the noisy end
    (``flow_time_alpha`` = 1 draws t uniformly). The denoiser sees ``t * FLOW_TIME_SCALE`` as a
    float timestep. No noise schedule, so any step count samples it.
    """

    timestep_dtype = torch.float32
    samplers = OBJECTIVE_KINDS["flow"].samplers
    max_steps = None

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        self.time_alpha = config.flow_time_alpha
        self.clip_sample = config.clip_sample

    def sample_time(
        self, batch: int, device: torch.device | str = "cpu", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Training times (batch,): Beta(alpha, 1) drawn by inverting its CDF t ** alpha, mapped
        into [0.001, 1] as pi0 maps it (``beta * 0.999 + 0.001``)."""
        uniform = torch.rand(batch, device=device, generator=generator)
        return uniform.pow(1.0 / self.time_alpha) * 0.999 + 0.001

    @staticmethod
    def interpolate(actions: torch.Tensor, noise: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """The point ``x_t = t * noise + (1 - t) * actions`` of each sample's path (time: (B,))."""
        t = time.reshape(-1, *([1] * (actions.ndim - 1)))
        return t * noise + (1 - t) * actions

    @staticmethod
    def velocity(denoiser: Denoiser) -> Denoiser:
        """The velocity field ``(x_t, t, condition) -> v`` that ``denoiser`` is trained to be."""

        def field(sample: torch.Tensor, time: torch.Tensor, condition: Any) -> torch.Tensor:
            return denoiser(sample, time * FLOW_TIME_SCALE, condition)

        return field

    def loss(self, denoiser: Denoiser, actions: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        # the noise is drawn before the times, as DDPMObjective draws it before the timesteps
        noise = torch.randn_like(actions)
        time = self.sample_time(actions.shape[0], actions.device)
        prediction = self.velocity(denoiser)(self.interpolate(actions, noise, time), time, condition)
        return F.mse_loss(prediction, noise - actions)

    def sampler(self, name: str) -> _VelocitySampler:
        _check_sampler(self, name, "flow")
        return _VelocitySampler(FlowMatchingSampler(), self.velocity)

    def finish(self, sample: torch.Tensor) -> torch.Tensor:
        return clip_actions(sample, self.clip_sample)


class _VelocitySampler:
    """A sampler called with the denoiser, integrating the velocity field the objective makes of it."""

    def __init__(self, integrator: FlowMatchingSampler, velocity: Callable[[Denoiser], Denoiser]) -> None:
        self.integrator, self.velocity = integrator, velocity

    def sample(self, denoiser: Denoiser, shape: tuple[int, ...], num_steps: int, **kwargs: Any) -> torch.Tensor:
        return self.integrator.sample(self.velocity(denoiser), shape, num_steps, **kwargs)

    def probe(self, denoiser: Denoiser, noise: torch.Tensor, num_steps: int, **kwargs: Any):
        """The denoiser-consistency probe's two velocities (see FlowMatchingSampler.probe)."""
        return self.integrator.probe(self.velocity(denoiser), noise, num_steps, **kwargs)


def clip_actions(sample: torch.Tensor, clip: bool) -> torch.Tensor:
    """A sampled chunk as actions: the controller takes them in [-1, 1] (the demonstrations'
    pd_ee_delta_pos range, unnormalized), and ``clip`` keeps every sampler's output there."""
    return sample.clamp(-1.0, 1.0) if clip else sample


def _check_sampler(objective: Objective, name: str, objective_name: str) -> None:
    if name not in objective.samplers:
        raise ValueError(
            f"the {objective_name} objective samples with {list(objective.samplers)}, got sampler {name!r}"
        )
