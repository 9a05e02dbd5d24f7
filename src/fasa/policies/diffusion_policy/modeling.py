"""The reference Diffusion Policy, implementing :class:`fasa.runtime.FASAPolicy`.

Observations are normalized with the training set's mean and std; the denoiser is
conditioned on the flattened ``obs_horizon`` normalized frames. FASA's signals come out of
that same forward: the proprio part (joint positions, velocities) for the MotionIndex and
the rest (object, goal and tool-centre poses) as the "visual" feature of a state policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fasa.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.unet import ConditionalUnet1D, freeze_unet
from fasa.runtime import Encoding
from fasa.sampling import DiffusersSampler, make_scheduler

MIN_STD = 1e-2
"""Observation dims that barely vary in the data are divided by this, not by ~0."""


class DiffusionPolicy(nn.Module):
    def __init__(self, config: DiffusionPolicyConfig, obs_mean=None, obs_std=None) -> None:
        super().__init__()
        self.config = config
        self.unet = ConditionalUnet1D(
            input_dim=config.act_dim,
            global_cond_dim=config.obs_horizon * config.obs_dim,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )
        mean = torch.zeros(config.obs_dim) if obs_mean is None else torch.as_tensor(obs_mean, dtype=torch.float32)
        std = torch.ones(config.obs_dim) if obs_std is None else torch.as_tensor(obs_std, dtype=torch.float32)
        self.register_buffer("obs_mean", mean.clone())
        self.register_buffer("obs_std", std.clamp_min(MIN_STD).clone())
        self.use_sampler("ddpm", config.num_inference_steps)
        self._traced_unet: torch.jit.ScriptModule | None = None

    # -- sampling ---------------------------------------------------------------------
    def noise_scheduler(self, name: str = "ddpm"):
        c = self.config
        config = {
            "num_train_timesteps": c.num_train_timesteps,
            "beta_schedule": c.beta_schedule,
            "prediction_type": c.prediction_type,
        }
        if name != "dpm":  # DPM-Solver has no x0 clipping; generate() clamps its output instead
            config["clip_sample"] = c.clip_sample
        return make_scheduler(name, **config)

    def use_sampler(self, name: str, base_steps: int) -> None:
        """Sample with scheduler ``name`` (ddpm, ddim, dpm) at ``base_steps`` by default."""
        if not 1 <= base_steps <= self.config.num_train_timesteps:
            raise ValueError(f"base_steps must be in [1, {self.config.num_train_timesteps}], got {base_steps=}")
        self.sampler_name = name
        self.sampler = DiffusersSampler(self.noise_scheduler(name))
        self.base_steps = base_steps

    def trace_for_inference(self) -> DiffusionPolicy:
        """Sample through a traced, frozen copy of the U-Net (same actions, faster on CPU).

        TorchScript's freezing folds the weights into the graph and skips Python dispatch,
        which dominates these small batch-1 convolutions: about 1.4x faster per denoising
        step on this project's CPU (`make timing`). Call again after changing the weights.
        """
        self.eval()
        c = self.config
        traced = freeze_unet(self.unet, c.pred_horizon, c.act_dim, c.obs_horizon * c.obs_dim)
        if traced is None:
            return self
        # a plain attribute, not a submodule: state_dict() and save() must not see it
        object.__setattr__(self, "_traced_unet", traced)
        return self

    @property
    def traced(self) -> bool:
        return self._traced_unet is not None

    def _denoise(self, sample: torch.Tensor, timestep: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        if self._traced_unet is None:
            return self.unet(sample, timestep, condition)
        # the trace fixed a (B,) timestep; diffusers hands out 0-d ones
        timestep = torch.as_tensor(timestep).reshape(-1).expand(sample.shape[0])
        return self._traced_unet(sample, timestep, condition)

    # -- FASAPolicy -------------------------------------------------------------------
    @torch.inference_mode()
    def encode(self, observation: np.ndarray) -> Encoding:
        """``observation``: the last ``obs_horizon`` state vectors, shape (obs_horizon, obs_dim)."""
        c = self.config
        obs = torch.as_tensor(np.asarray(observation), dtype=torch.float32)
        if obs.shape != (c.obs_horizon, c.obs_dim):
            raise ValueError(f"observation must have shape {(c.obs_horizon, c.obs_dim)}, got {tuple(obs.shape)}")
        normalized = (obs - self.obs_mean) / self.obs_std
        current = normalized[-1].numpy().astype(np.float64)
        j = c.num_joints
        return Encoding(
            condition=normalized.reshape(1, -1),
            qpos=current[:j],
            qvel=current[j : 2 * j],
            vision=current[2 * j :],
        )

    @torch.inference_mode()
    def generate(self, encoding: Encoding, num_steps: int, generator: torch.Generator | None = None) -> np.ndarray:
        """An action chunk of shape (act_horizon, act_dim) from ``num_steps`` denoising steps."""
        c = self.config
        condition = encoding.condition
        trajectory = self.sampler.sample(
            self._denoise,
            (condition.shape[0], c.pred_horizon, c.act_dim),
            num_steps,
            condition=condition,
            generator=generator,
        )
        if c.clip_sample:
            trajectory = trajectory.clamp(-1.0, 1.0)
        start = c.obs_horizon - 1
        return trajectory[0, start : start + c.act_horizon].numpy()

    # -- training ---------------------------------------------------------------------
    def compute_loss(self, obs: torch.Tensor, actions: torch.Tensor, scheduler) -> torch.Tensor:
        """Denoising loss on a batch: obs (B, obs_horizon, obs_dim), actions (B, pred_horizon, act_dim)."""
        condition = ((obs - self.obs_mean) / self.obs_std).flatten(1)
        noise = torch.randn_like(actions)
        timesteps = torch.randint(0, self.config.num_train_timesteps, (actions.shape[0],), device=actions.device)
        noisy = scheduler.add_noise(actions, noise, timesteps)
        prediction = self.unet(noisy, timesteps, condition)
        target = noise if self.config.prediction_type == "epsilon" else actions
        return F.mse_loss(prediction, target)

    # -- checkpoints ------------------------------------------------------------------
    def save(self, directory: str | Path, extra: dict | None = None, half: bool = True) -> None:
        """Weights as safetensors (fp16 by default: half the size, same actions within noise) + JSON."""
        tensors = {k: (v.half() if half and v.is_floating_point() else v) for k, v in self.state_dict().items()}
        save_checkpoint(
            Path(directory), tensors, {"policy": "diffusion_policy", "config": self.config.to_dict(), **(extra or {})}
        )

    @classmethod
    def load(cls, directory: str | Path) -> DiffusionPolicy:
        directory = Path(directory)
        tensors, meta = load_checkpoint(directory)
        if meta.get("policy") != "diffusion_policy" or "config" not in meta:
            raise CheckpointError(f"{directory / 'config.json'}: not a fasa diffusion_policy checkpoint")
        try:
            config = DiffusionPolicyConfig.from_dict(meta["config"])
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{directory / 'config.json'}: invalid policy config ({error})") from None
        policy = cls(config)
        expected = policy.state_dict()
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        wrong = sorted(k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape)
        if missing or unexpected or wrong:
            raise CheckpointError(
                f"{directory / 'model.safetensors'}: weights do not match the config "
                f"(missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shape {wrong[:3]})"
            )
        policy.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in tensors.items()})
        policy.extra = {k: v for k, v in meta.items() if k not in ("policy", "config")}
        return policy.eval()
