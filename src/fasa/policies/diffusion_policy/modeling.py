"""The reference Diffusion Policy, implementing :class:`fasa.runtime.FASAPolicy`.

States are normalized with the training set's mean and std; the denoiser is conditioned
on the flattened ``obs_horizon`` normalized states (a visuomotor policy puts each camera
frame's encoder feature beside its state). FASA's signals come out of that same forward:
the proprio part (joint positions, velocities) for the MotionIndex, and as the visual
feature the image encoder's output, or for a state policy the rest of the state (object,
goal and tool-centre poses).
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
from fasa.policies.diffusion_policy.vision import PlainConvEncoder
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
            global_cond_dim=config.global_cond_dim,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )
        mean = torch.zeros(config.obs_dim) if obs_mean is None else torch.as_tensor(obs_mean, dtype=torch.float32)
        std = torch.ones(config.obs_dim) if obs_std is None else torch.as_tensor(obs_std, dtype=torch.float32)
        self.encoder = (
            PlainConvEncoder(config.image_size, config.vision_feature_dim, config.encoder_channels)
            if config.uses_images
            else None
        )
        self.privileged_head = (
            nn.Linear(config.vision_feature_dim, config.privileged_dim) if config.privileged_dim else None
        )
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
        which dominates these small batch-1 convolutions: 1.52x faster per denoising step
        on this project's CPU (`make timing`, results/timing.json). Call again after changing the weights.
        """
        self.eval()
        c = self.config
        traced = freeze_unet(self.unet, c.pred_horizon, c.act_dim, c.global_cond_dim)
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
    def condition(self, state: torch.Tensor, frames: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The denoiser's condition from a batch of observations, and each frame's feature.

        ``state``: (B, obs_horizon, obs_dim); ``frames``: uint8 (B, obs_horizon, H, W, 3) for a
        visuomotor policy. Returns the flat condition (B, global_cond_dim) and the per-frame
        features (B, obs_horizon, F): the image encoder's output, or for a state policy the
        normalized world part of the state. FASA reads the current frame's row.
        """
        c = self.config
        normalized = (state - self.obs_mean) / self.obs_std
        if self.encoder is None:
            return normalized.flatten(1), normalized[..., 2 * c.num_joints :]
        if frames is None:
            raise ValueError("a visuomotor policy needs camera frames")
        batch, horizon = frames.shape[:2]
        features = self.encoder(frames.reshape(batch * horizon, *frames.shape[2:])).reshape(batch, horizon, -1)
        return torch.cat([features, normalized], dim=-1).flatten(1), features

    @torch.inference_mode()
    def encode(self, observation: np.ndarray | dict) -> Encoding:
        """The last ``obs_horizon`` observations: a state array (obs_horizon, obs_dim), or for a
        visuomotor policy ``{"state": (obs_horizon, obs_dim), "rgb": uint8 (obs_horizon, H, W, 3)}``.

        One forward: the encoder runs once over the observed frames, and the same output
        conditions the denoiser and becomes FASA's visual feature (no extra encoder call).
        """
        c = self.config
        if c.uses_images:
            if not isinstance(observation, dict) or set(observation) != {"state", "rgb"}:
                raise ValueError("a visuomotor policy takes {'state': ..., 'rgb': ...} observations")
            state, frames = observation["state"], torch.as_tensor(np.asarray(observation["rgb"]))
            side = c.image_size
            if frames.shape != (c.obs_horizon, side, side, 3) or frames.dtype != torch.uint8:
                raise ValueError(
                    f"rgb must be uint8 of shape {(c.obs_horizon, side, side, 3)}, "
                    f"got {frames.dtype} {tuple(frames.shape)}"
                )
            frames = frames[None]
        else:
            state, frames = observation, None
        obs = torch.as_tensor(np.asarray(state), dtype=torch.float32)
        if obs.shape != (c.obs_horizon, c.obs_dim):
            raise ValueError(f"observation must have shape {(c.obs_horizon, c.obs_dim)}, got {tuple(obs.shape)}")
        condition, features = self.condition(obs[None], frames)
        current = ((obs[-1] - self.obs_mean) / self.obs_std).numpy().astype(np.float64)
        j = c.num_joints
        return Encoding(
            condition=condition,
            qpos=current[:j],
            qvel=current[j : 2 * j],
            vision=features[0, -1].numpy().astype(np.float64),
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
    def compute_loss(self, *args, **kwargs) -> torch.Tensor:
        """The training loss on a batch: ``losses(...)["loss"]`` (same arguments)."""
        return self.losses(*args, **kwargs)["loss"]

    def losses(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        scheduler,
        frames: torch.Tensor | None = None,
        privileged: torch.Tensor | None = None,
        privileged_weight: float = 1.0,
    ) -> dict[str, torch.Tensor]:
        """The training loss and its terms on a batch: obs (B, obs_horizon, obs_dim),
        actions (B, pred_horizon, act_dim),
        for a visuomotor policy uint8 frames (B, obs_horizon, H, W, 3) (the encoder trains with the
        denoiser), and for one with a privileged head the normalized simulator state of each
        frame (B, obs_horizon, privileged_dim), which the head regresses from the frame's feature.
        ``loss`` = ``denoise`` + ``privileged_weight`` x ``privileged`` (where there is a head)."""
        condition, features = self.condition(obs, frames)
        noise = torch.randn_like(actions)
        timesteps = torch.randint(0, self.config.num_train_timesteps, (actions.shape[0],), device=actions.device)
        noisy = scheduler.add_noise(actions, noise, timesteps)
        prediction = self.unet(noisy, timesteps, condition)
        target = noise if self.config.prediction_type == "epsilon" else actions
        parts = {"denoise": F.mse_loss(prediction, target)}
        if self.privileged_head is not None:
            expected = (*features.shape[:2], self.config.privileged_dim)
            if privileged is None or tuple(privileged.shape) != expected:
                got = None if privileged is None else tuple(privileged.shape)
                raise ValueError(
                    f"a policy with a privileged head needs privileged states of shape {expected}, got {got}"
                )
            parts["privileged"] = F.mse_loss(self.privileged_head(features), privileged)
        parts["loss"] = parts["denoise"] + privileged_weight * parts.get("privileged", 0.0)
        return parts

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
