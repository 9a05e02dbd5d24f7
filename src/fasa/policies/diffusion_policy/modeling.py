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
            PlainConvEncoder(
                config.image_size, config.vision_feature_dim, config.encoder_channels, config.encoder_keypoints
            )
            if config.uses_images
            else None
        )
        self.privileged_head = (
            nn.Linear(config.vision_feature_dim, config.privileged_dim) if config.privileged_dim else None
        )
        self.register_buffer("obs_mean", mean.clone())
        self.register_buffer("obs_std", std.clamp_min(MIN_STD).clone())
        self.state_head = None
        if config.state_completion is not None:
            # the completed state is normalized as the state policy whose denoiser reads it was
            width = len(config.state_completion)
            self.state_head = nn.Linear(config.vision_feature_dim + config.obs_dim, config.estimated_dims)
            self.register_buffer("completed_mean", torch.zeros(width))
            self.register_buffer("completed_std", torch.ones(width))
            source = torch.tensor(config.state_completion)
            copied, estimated, derived = (
                torch.nonzero(mask)[:, 0] for mask in (source >= 0, source == -1, source == -2)
            )
            # cat([copied, estimated, derived dims])[..., order] puts every dim back in its place
            order = torch.argsort(torch.cat([copied, estimated, derived]))
            self.register_buffer("_copy_from", source[copied], persistent=False)
            self.register_buffer("_copied_at", copied, persistent=False)
            self.register_buffer("_estimated_at", estimated, persistent=False)
            self.register_buffer("_derived_at", derived, persistent=False)
            self.register_buffer("_order", order, persistent=False)
            # normalized derived dims = [normalized rgb state, estimated dims] @ weight.T + bias
            self.register_buffer("derived_weight", torch.zeros(config.derived_dims, config.obs_dim + len(estimated)))
            self.register_buffer("derived_bias", torch.zeros(config.derived_dims))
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
        if self.state_head is None:
            return torch.cat([features, normalized], dim=-1).flatten(1), features
        return self.complete_state(state, features, normalized).flatten(1), features

    def estimate_state(self, features: torch.Tensor, normalized: torch.Tensor) -> torch.Tensor:
        """The head's estimate of the completed state's missing dims, in its normalized units."""
        return self.state_head(torch.cat([features, normalized], dim=-1))

    def complete_state(self, state: torch.Tensor, features: torch.Tensor, normalized: torch.Tensor) -> torch.Tensor:
        """The normalized completed state (B, T, len(state_completion)): copied dims from the
        rgb state, the rest estimated from each frame's feature."""
        copied = state[..., self._copy_from]
        copied = (copied - self.completed_mean[self._copied_at]) / self.completed_std[self._copied_at]
        estimated = self.estimate_state(features, normalized)
        derived = torch.cat([normalized, estimated], dim=-1) @ self.derived_weight.T + self.derived_bias
        return torch.cat([copied, estimated, derived], dim=-1)[..., self._order]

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
        denoise: bool = True,
    ) -> dict[str, torch.Tensor]:
        """The training loss and its terms on a batch: obs (B, obs_horizon, obs_dim),
        actions (B, pred_horizon, act_dim),
        for a visuomotor policy uint8 frames (B, obs_horizon, H, W, 3) (the encoder trains with the
        denoiser), and for one with a privileged head the normalized simulator state of each
        frame (B, obs_horizon, privileged_dim), which the head regresses from the frame's feature.
        ``loss`` = ``denoise`` + ``privileged_weight`` x ``privileged`` (where there is a head).
        A state-completing policy takes in ``privileged`` the normalized targets of its estimated
        dims (B, obs_horizon, estimated_dims) and adds ``estimate``, its head's error, the same way;
        ``denoise=False`` skips the U-Net (training the encoder and head alone)."""
        condition, features = self.condition(obs, frames)
        parts = {}
        if denoise:
            noise = torch.randn_like(actions)
            timesteps = torch.randint(0, self.config.num_train_timesteps, (actions.shape[0],), device=actions.device)
            noisy = scheduler.add_noise(actions, noise, timesteps)
            prediction = self.unet(noisy, timesteps, condition)
            target = noise if self.config.prediction_type == "epsilon" else actions
            parts["denoise"] = F.mse_loss(prediction, target)
        if self.state_head is not None:
            _check_target(
                privileged,
                (*features.shape[:2], self.config.estimated_dims),
                "a state-completing policy needs the estimated dims' normalized targets",
            )
            normalized = (obs - self.obs_mean) / self.obs_std
            parts["estimate"] = F.mse_loss(self.estimate_state(features, normalized), privileged)
        if self.privileged_head is not None:
            _check_target(
                privileged,
                (*features.shape[:2], self.config.privileged_dim),
                "a policy with a privileged head needs privileged states",
            )
            parts["privileged"] = F.mse_loss(self.privileged_head(features), privileged)
        auxiliary = parts.get("privileged", parts.get("estimate", 0.0))
        parts["loss"] = parts.get("denoise", 0.0) + privileged_weight * auxiliary
        return parts

    @classmethod
    def completing(
        cls,
        state_policy: DiffusionPolicy,
        state_completion: list[int],
        image_size: int,
        vision_feature_dim: int,
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
        encoder_keypoints: int = 0,
        derived_map: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> DiffusionPolicy:
        """A visuomotor policy on ``state_policy``'s denoiser: its encoder and head (untrained)
        fill the state dims that ``state_completion`` marks -1 from the camera.

        The U-Net's weights and the completed state's normalization are the state policy's and
        stay frozen; ``obs_mean``/``obs_std`` normalize the rgb state (``len(obs_mean)`` dims).
        ``derived_map``: the -2 dims' affine map in raw units, ``(A, k)`` as
        :func:`fasa.data.demos.find_derived_dims` returns it.
        """
        source = state_policy.config
        if source.uses_images:
            raise ValueError("completing() builds on a state policy, got a visuomotor one")
        if len(state_completion) != source.obs_dim:
            raise ValueError(
                f"state_completion has {len(state_completion)} entries, the state policy's obs_dim is {source.obs_dim}"
            )
        settings = {k: v for k, v in source.to_dict().items() if k not in ("obs_dim", "extra")}
        config = DiffusionPolicyConfig(
            **settings
            | {
                "obs_dim": len(obs_mean),
                "image_size": image_size,
                "vision_feature_dim": vision_feature_dim,
                "encoder_keypoints": encoder_keypoints,
                "state_completion": tuple(state_completion),
            }
        )
        policy = cls(config, obs_mean=obs_mean, obs_std=obs_std)
        policy.unet.load_state_dict(state_policy.unet.state_dict())
        policy.unet.requires_grad_(False)
        policy.completed_mean.copy_(state_policy.obs_mean)
        policy.completed_std.copy_(state_policy.obs_std)
        if config.derived_dims:
            if derived_map is None:
                raise ValueError(f"state_completion derives {config.derived_dims} dims: pass their derived_map")
            policy._set_derived_map(*derived_map)
        return policy

    def _set_derived_map(self, weight: np.ndarray, bias: np.ndarray) -> None:
        """Store the derived dims' raw-unit map ``A @ [rgb state, estimated dims] + k`` in the
        normalized units the layers work in."""
        mean, std = self.completed_mean.double(), self.completed_std.double()
        inputs_mean = torch.cat([self.obs_mean.double(), mean[self._estimated_at]])
        inputs_std = torch.cat([self.obs_std.double(), std[self._estimated_at]])
        weight, bias = torch.as_tensor(weight, dtype=torch.float64), torch.as_tensor(bias, dtype=torch.float64)
        expected = (self.config.derived_dims, len(inputs_mean))
        if tuple(weight.shape) != expected or tuple(bias.shape) != expected[:1]:
            raise ValueError(f"derived_map must be A {expected} and k {expected[:1]}, got {tuple(weight.shape)}")
        derived_std = std[self._derived_at]
        self.derived_weight.copy_(weight * inputs_std / derived_std[:, None])
        self.derived_bias.copy_((weight @ inputs_mean + bias - mean[self._derived_at]) / derived_std)

    def estimation_targets(self, full_states: np.ndarray) -> np.ndarray:
        """The head's training targets from flat simulator states (N, len(state_completion)): the
        camera-only dims, normalized as the frozen denoiser reads them."""
        estimated = self._estimated_at.numpy()
        mean, std = self.completed_mean.numpy()[estimated], self.completed_std.numpy()[estimated]
        return ((full_states[:, estimated] - mean) / std).astype(np.float32)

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


def _check_target(target: torch.Tensor | None, expected: tuple[int, ...], what: str) -> None:
    if target is None or tuple(target.shape) != expected:
        got = None if target is None else tuple(target.shape)
        raise ValueError(f"{what} of shape {expected}, got {got}")
