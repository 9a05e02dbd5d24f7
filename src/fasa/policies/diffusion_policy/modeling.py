"""The Diffusion Policy family, implementing :class:`fasa.runtime.FASAPolicy`.

The policy composes its parts and conditions the denoiser; each part is its own module, and
the three policy classes differ only in the two parts the config names: Chi et al.'s Diffusion
Policy (``unet1d`` + ``ddpm``), the RDT-style transformer (``dit`` + ``ddpm`` predicting the
clean sample) and the flow-matching policy (``dit`` + ``flow``):

* :mod:`~fasa.policies.normalization`: the observation's normalization;
* :mod:`~fasa.policies.diffusion_policy.vision`: the image encoder of a visuomotor policy;
* :mod:`~fasa.policies.completion`: the state dims only the camera shows, for a state
  policy's denoiser;
* :mod:`~fasa.policies.diffusion_policy.registry`: the denoiser network and the objective
  (training loss, samplers), by the names the config gives;
* :mod:`~fasa.policies.diffusion_policy.tracing`: the frozen denoiser for inference;
* :mod:`~fasa.policies.checkpoint`: the files.

The denoiser is conditioned on the flattened ``obs_horizon`` normalized states (a
visuomotor policy puts each camera frame's encoder feature beside its state, or feeds the
completed state). FASA's signals come out of that same forward: the proprio part (joint
positions, velocities) for the MotionIndex, and as the visual feature the image encoder's
output, or for a state policy the rest of the state (object, goal and tool-centre poses).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fasa.policies.checkpoint import (
    WEIGHTS_FILE,
    CheckpointError,
    keep_key_names,
    load_checkpoint,
    load_into,
    save_module,
)
from fasa.policies.completion import StateCompletion
from fasa.policies.diffusion_policy.completing import completing_policy
from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.registry import build_denoiser, build_objective
from fasa.policies.diffusion_policy.vision import PlainConvEncoder
from fasa.policies.normalization import Normalizer
from fasa.probe import ProbeOutcome, sample_probed
from fasa.request import Guide
from fasa.runtime import Batching, Encoding
from fasa.sampling.engines import DEFAULT_ENGINE, DenoiserSignature, Engine, build_engine, check_device

POLICY_NAME = "diffusion_policy"
"""The ``policy`` entry of this policy's config.json."""

STORED_NAMES = {
    "normalizer.mean": "obs_mean",
    "normalizer.std": "obs_std",
    "completion.head.": "state_head.",
    "completion.target.mean": "completed_mean",
    "completion.target.std": "completed_std",
    "completion.derived_": "derived_",
}
"""How the parts' tensors are named in model.safetensors: the layout of the checkpoints
shipped before the policy was split into parts, which must keep loading as they are."""
UNET_STORED_NAMES = STORED_NAMES | {"denoiser.": "unet."}
"""A U-Net's weights are stored as ``unet.*`` (that layout); another denoiser's as ``denoiser.*``."""


class Conditioning(NamedTuple):
    """What one forward over a batch of observations gives."""

    condition: torch.Tensor
    """The denoiser's condition (B, global_cond_dim)."""
    features: torch.Tensor
    """Each frame's feature (B, obs_horizon, F): the image encoder's output, or for a state
    policy the normalized world part of the state. FASA reads the current frame's row."""
    normalized: torch.Tensor
    """The normalized states (B, obs_horizon, obs_dim)."""
    estimate: torch.Tensor | None
    """A state-completing policy's estimate of the camera-only dims (B, obs_horizon, k)."""


class DiffusionPolicy(nn.Module):
    """A Diffusion Policy of ``config``; ``obs_mean``/``obs_std`` are the training states'
    statistics (default: the identity, until a checkpoint's weights are loaded)."""

    def __init__(
        self,
        config: DiffusionPolicyConfig,
        obs_mean: np.ndarray | torch.Tensor | None = None,
        obs_std: np.ndarray | torch.Tensor | None = None,
        action_scale: Normalizer | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.objective = build_objective(config)
        # built in this order: a seeded run initializes the weights as it always has
        self.denoiser = build_denoiser(config)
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
        self.normalizer = Normalizer(
            np.zeros(config.obs_dim) if obs_mean is None else obs_mean,
            np.ones(config.obs_dim) if obs_std is None else obs_std,
        )
        self.completion = (
            StateCompletion(config.state_completion, config.obs_dim, config.vision_feature_dim)
            if config.state_completion is not None
            else None
        )
        # minmax: the denoiser samples in [-1, 1] units of the demonstrations' action range
        self.action_normalizer = (
            (action_scale or Normalizer.identity(config.act_dim)) if config.action_normalization == "minmax" else None
        )
        keep_key_names(self, UNET_STORED_NAMES if config.denoiser == "unet1d" else STORED_NAMES)
        # a loaded checkpoint's config.json entries besides the config (training record, fasa_stats)
        self.extra: dict = {}
        self.use_sampler(config.sampler, config.num_inference_steps)
        self._engine: Engine | None = None  # a plain object, not a submodule: state_dict() never sees it
        self.guidance = "inpaint"
        """How a guide's target is kept (:meth:`use_guidance`)."""

    # -- sampling ---------------------------------------------------------------------
    def use_sampler(self, name: str, base_steps: int) -> None:
        """Sample with sampler ``name`` at ``base_steps`` by default: one of the objective's
        (ddpm, ddim, dpm for the ddpm objective; euler for flow)."""
        limit = self.objective.max_steps
        if base_steps < 1 or (limit is not None and base_steps > limit):
            raise ValueError(f"base_steps must be in [1, {limit if limit is not None else 'any'}], got {base_steps=}")
        self.sampler_name = name
        self.sampler = self.objective.sampler(name)
        self.base_steps = base_steps

    def use_guidance(self, name: str) -> DiffusionPolicy:
        """How ``generate`` keeps a guide's target: ``inpaint`` (forward-only, every sampler and engine:
        :mod:`fasa.sampling.inpainting`) or ``autograd`` (RTC's own pseudo-inverse guidance, the reference: a flow
        policy on the eager engine only, since it differentiates the denoiser)."""
        if name not in ("inpaint", "autograd"):
            raise ValueError(f"guidance must be 'inpaint' or 'autograd', got {name!r}")
        if name == "autograd" and self.config.objective != "flow":
            raise ValueError(
                f"autograd guidance is RTC's flow-matching form; this policy's objective is {self.config.objective}"
            )
        self.guidance = name
        return self

    def trace_for_inference(self) -> DiffusionPolicy:
        """Sample through a traced, frozen copy of the denoiser (same actions, faster on a CPU).

        Call again after changing the weights (see :mod:`fasa.policies.diffusion_policy.tracing`).
        """
        return self.use_engine("traced")

    def use_engine(
        self, name: str = DEFAULT_ENGINE, device: str = "cpu", threads: int | None = None
    ) -> DiffusionPolicy:
        """Sample through engine ``name`` (see :mod:`fasa.sampling.engines`) on ``device``: a copy of the
        denoiser made now, so call again after changing the weights. ``eager`` samples the module itself."""
        self.to(check_device(device)).eval()
        engine = build_engine(name, self.denoiser, self.denoiser_signature, device=device, threads=threads)
        self._engine = None if engine.name == "eager" and not engine.fallback else engine
        return self

    @property
    def denoiser_signature(self) -> DenoiserSignature:
        """What the denoiser takes (the sample's shape, the condition's width, the timestep's dtype): what an engine
        is built and measured on."""
        c = self.config
        return DenoiserSignature((c.pred_horizon, c.act_dim), c.global_cond_dim, self.objective.timestep_dtype)

    @property
    def engine(self) -> str:
        """The engine that samples: eager, traced, onnxruntime, openvino or auto."""
        return self._engine.name if self._engine is not None else "eager"

    @property
    def engine_choices(self) -> dict[int, str]:
        """Under ``auto``: the engine each batch-size bucket measured so far runs on (else empty)."""
        return dict(getattr(self._engine, "choices", {}) or {})

    @property
    def _traced(self) -> Engine | None:
        # the name the serving code reads the inference denoiser by
        return self._engine

    @property
    def traced(self) -> bool:
        return self.engine == "traced"

    @property
    def device(self) -> torch.device:
        return self.normalizer.mean.device

    # -- FASAPolicy's optional members (fasa.runtime.POLICY_DEFAULTS), read by the harness ----------
    @property
    def obs_horizon(self) -> int:
        return self.config.obs_horizon

    @property
    def uses_images(self) -> bool:
        return self.config.uses_images

    @property
    def image_size(self) -> int | None:
        return self.config.image_size if self.config.uses_images else None

    @property
    def obs_dim(self) -> int:
        return self.config.obs_dim

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.config.act_horizon, self.config.act_dim)

    @property
    def fasa_stats(self) -> dict | None:
        return self.extra.get("fasa_stats")

    @property
    def onehot_tasks(self) -> tuple[str, ...] | None:
        return tuple(self.config.tasks) if self.config.task_embedding == "onehot" else None

    def batching(self) -> Batching:
        """What `fasa serve`'s continuous batcher denoises with: the sampler, the engine's denoiser (or the module)."""
        c = self.config
        return Batching(
            sampler=self.sampler,
            denoiser=self._engine or self.denoiser,
            sample_shape=(c.pred_horizon, c.act_dim),
            finish=self.chunk_actions,
            timestep_dtype=getattr(self.objective, "timestep_dtype", None),
        )

    # -- FASAPolicy -------------------------------------------------------------------
    def condition(self, state: torch.Tensor, frames: torch.Tensor | None = None) -> Conditioning:
        """One forward over a batch of observations: ``state`` (B, obs_horizon, obs_dim), and for
        a visuomotor policy uint8 ``frames`` (B, obs_horizon, H, W, 3)."""
        c = self.config
        normalized = self.normalizer(state)
        if self.encoder is None:
            if c.task_dims:  # the task one-hot conditions the denoiser but is no part of FASA's feature
                world = normalized[..., 2 * c.num_joints : c.obs_dim - c.task_dims]
                return Conditioning(normalized.flatten(1), world, normalized, None)
            return Conditioning(normalized.flatten(1), normalized[..., 2 * c.num_joints :], normalized, None)
        if frames is None:
            raise ValueError("a visuomotor policy needs camera frames")
        batch, horizon = frames.shape[:2]
        features = self.encoder(frames.reshape(batch * horizon, *frames.shape[2:])).reshape(batch, horizon, -1)
        if self.completion is None:
            return Conditioning(torch.cat([features, normalized], dim=-1).flatten(1), features, normalized, None)
        completed, estimate = self.completion(state, features, normalized)
        return Conditioning(completed.flatten(1), features, normalized, estimate)

    @torch.inference_mode()
    def encode(self, observation: np.ndarray | dict) -> Encoding:
        """The last ``obs_horizon`` observations: a state array (obs_horizon, obs_dim), or for a
        visuomotor policy ``{"state": (obs_horizon, obs_dim), "rgb": uint8 (obs_horizon, H, W, 3)}``.

        One forward: the encoder runs once over the observed frames, and the same output
        conditions the denoiser and becomes FASA's visual feature (no extra encoder call).
        """
        state, frames = self._observation_tensors(observation)
        device = self.device  # a policy moved to a GPU (use_engine) encodes there
        observed = self.condition(state[None].to(device), None if frames is None else frames.to(device))
        current = observed.normalized[0, -1].cpu().numpy().astype(np.float64)
        j = self.config.num_joints
        return Encoding(
            condition=observed.condition,
            qpos=current[:j],
            qvel=current[j : 2 * j],
            vision=observed.features[0, -1].cpu().numpy().astype(np.float64),
        )

    def _observation_tensors(self, observation: np.ndarray | dict) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One observation as a float32 state (obs_horizon, obs_dim) and uint8 frames (1, obs_horizon, H, W, 3)."""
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
        state = torch.as_tensor(np.asarray(state), dtype=torch.float32)
        if state.shape != (c.obs_horizon, c.obs_dim):
            raise ValueError(f"observation must have shape {(c.obs_horizon, c.obs_dim)}, got {tuple(state.shape)}")
        return state, frames

    @property
    def guide_horizon(self) -> int:
        """The most actions ``generate`` returns from the newest observation's step (a :class:`~fasa.request.Guide`'s
        longest ``length``): the prediction window past its ``obs_horizon - 1`` steps of the past."""
        return self.config.pred_horizon - (self.config.obs_horizon - 1)

    @torch.inference_mode()
    def generate(
        self,
        encoding: Encoding,
        num_steps: int,
        generator: torch.Generator | None = None,
        guide: Guide | None = None,
    ) -> np.ndarray:
        """An action chunk of shape (act_horizon, act_dim) from ``num_steps`` denoising steps.

        ``guide`` (asynchronous execution, :mod:`fasa.request`): the chunk holds ``guide.length`` actions from the
        newest observation's step instead, and where the guide has a target, the window is inpainted toward it
        (:meth:`inpainting`). None: today's sampling, bit for bit.
        """
        c = self.config
        condition = encoding.condition
        shape = (condition.shape[0], c.pred_horizon, c.act_dim)
        denoiser = self._engine or self.denoiser
        if guide is None:
            trajectory = self.sampler.sample(
                denoiser, shape, num_steps, condition=condition, generator=generator, device=condition.device
            )
            return self.chunk_actions(trajectory)
        known = self.inpainting(guide, condition.device)
        if known and self.guidance == "autograd":
            if self._engine is not None:
                raise ValueError(
                    f"autograd guidance differentiates the eager module; the policy samples on {self.engine}"
                )
            known["guidance"] = "autograd"
        trajectory = self.sampler.sample(
            denoiser, shape, num_steps, condition=condition, generator=generator, device=condition.device, **known
        )
        return self.chunk_actions(trajectory, guide.length)

    def inpainting(self, guide: Guide, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """A guide as the sampler's ``prefix`` and ``mask`` (none where it has no target): its actions min-max
        normalized as the denoiser samples them (``action_normalizer``, the inverse of :meth:`chunk_actions`'
        denormalizing), placed at the window's index ``obs_horizon - 1`` on (the newest observation's step), with
        weight 0 on the past indices before it and on the indices past the guide's actions."""
        c = self.config
        if guide.length > self.guide_horizon:
            raise ValueError(
                f"a guide of {guide.length} actions exceeds the window's {self.guide_horizon} "
                f"(pred_horizon {c.pred_horizon} - (obs_horizon {c.obs_horizon} - 1))"
            )
        if guide.target is None:
            return {}
        target = torch.as_tensor(np.asarray(guide.target), dtype=torch.float32, device=device)
        if target.shape[1] != c.act_dim:
            raise ValueError(f"a guide's actions must have act_dim={c.act_dim} dims, got {target.shape[1]}")
        if self.action_normalizer is not None:
            target = self.action_normalizer(target)
        start, n = c.obs_horizon - 1, target.shape[0]
        prefix = torch.zeros((1, c.pred_horizon, c.act_dim), device=device)
        mask = torch.zeros(c.pred_horizon, device=device)
        prefix[0, start : start + n] = target
        mask[start : start + n] = torch.as_tensor(np.asarray(guide.weights), dtype=torch.float32, device=device)
        return {"prefix": prefix, "mask": mask}

    @torch.inference_mode()
    def generate_probed(
        self,
        encoding: Encoding,
        tau: float,
        lo: int,
        hi: int,
        generator: torch.Generator | None = None,
        guide: Guide | None = None,
    ) -> tuple[np.ndarray, ProbeOutcome]:
        """An action chunk at the step count the denoiser-consistency probe picks in [lo, hi]
        (see :mod:`fasa.probe`), from the noise ``generate`` would draw; ``guide`` as in :meth:`generate` (the probe
        measures the first two calls of the run without it; the inpainted run reuses the calls it shares with them
        and counts the others)."""
        c = self.config
        condition = encoding.condition
        sampler = self.sampler if guide is None else _Inpainted(self.sampler, self.inpainting(guide, condition.device))
        trajectory, outcome = sample_probed(
            sampler,
            self._engine or self.denoiser,
            (condition.shape[0], c.pred_horizon, c.act_dim),
            tau,
            lo,
            hi,
            condition=condition,
            generator=generator,
        )
        return self.chunk_actions(trajectory, None if guide is None else guide.length), outcome

    def chunk_actions(self, trajectory: torch.Tensor, length: int | None = None) -> np.ndarray:
        """The executed part of a sampled trajectory (1, pred_horizon, act_dim), as actions (what generate returns):
        ``length`` actions from the newest observation's step (None: ``act_horizon``)."""
        c = self.config
        start = c.obs_horizon - 1
        chunk = self.objective.finish(trajectory)[0, start : start + (c.act_horizon if length is None else length)]
        if self.action_normalizer is not None:
            chunk = self.action_normalizer.denormalize(chunk)
        return chunk.cpu().numpy()

    # -- training ---------------------------------------------------------------------
    def compute_loss(self, *args, **kwargs) -> torch.Tensor:
        """The training loss on a batch: ``losses(...)["loss"]`` (same arguments)."""
        return self.losses(*args, **kwargs)["loss"]

    def losses(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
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
        ``denoise=False`` skips the denoiser (training the encoder and head alone)."""
        observed = self.condition(obs, frames)
        parts = {}
        if denoise:
            if self.action_normalizer is not None:
                actions = self.action_normalizer(actions)
            parts["denoise"] = self.objective.loss(self.denoiser, actions, observed.condition)
        if self.completion is not None:
            _check_target(
                privileged,
                (*observed.features.shape[:2], self.config.estimated_dims),
                "a state-completing policy needs the estimated dims' normalized targets",
            )
            parts["estimate"] = F.mse_loss(observed.estimate, privileged)
        if self.privileged_head is not None:
            _check_target(
                privileged,
                (*observed.features.shape[:2], self.config.privileged_dim),
                "a policy with a privileged head needs privileged states",
            )
            parts["privileged"] = F.mse_loss(self.privileged_head(observed.features), privileged)
        auxiliary = parts.get("privileged", parts.get("estimate", 0.0))
        parts["loss"] = parts.get("denoise", 0.0) + privileged_weight * auxiliary
        return parts

    # a visuomotor policy on a state policy's frozen denoiser (its first argument is the class, as here)
    completing = classmethod(completing_policy)

    def estimation_targets(self, full_states: np.ndarray) -> np.ndarray:
        """A state-completing policy's head targets from flat simulator states (N, len(state_completion))."""
        if self.completion is None:
            raise ValueError("estimation_targets() needs a state-completing policy")
        return self.completion.targets(full_states)

    # -- checkpoints ------------------------------------------------------------------
    def save(self, directory: str | Path, extra: dict | None = None, half: bool = True) -> None:
        """Weights as safetensors (fp16 by default: half the size, same actions within noise) + JSON."""
        meta = {"policy": POLICY_NAME, "config": self.config.to_dict(), **(extra or {})}
        save_module(Path(directory), self, meta, half)

    @classmethod
    def load(cls, directory: str | Path, engine: str | None = None, device: str = "cpu") -> DiffusionPolicy:
        """The checkpoint in ``directory``; with ``engine`` (see :meth:`use_engine`), sampling through it on
        ``device``."""
        directory = Path(directory)
        tensors, meta = load_checkpoint(directory)
        if meta.get("policy") != POLICY_NAME or "config" not in meta:
            raise CheckpointError(f"{directory / 'config.json'}: not a fasa {POLICY_NAME} checkpoint")
        try:
            policy = cls(DiffusionPolicyConfig.from_dict(meta["config"]))
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{directory / 'config.json'}: invalid policy config ({error})") from None
        load_into(policy, tensors, directory / WEIGHTS_FILE)
        policy.extra = {k: v for k, v in meta.items() if k not in ("policy", "config")}
        if engine is not None or device != "cpu":
            policy.use_engine(engine or "eager", device)
        return policy.eval()


class _Inpainted:
    """A sampler whose ``sample`` inpaints ``known`` (its ``prefix`` and ``mask``): the probe's own loop
    (:func:`fasa.probe.sample_probed`) samples through it unchanged."""

    def __init__(self, sampler, known: dict[str, torch.Tensor]) -> None:
        self.sampler, self.known = sampler, known

    def probe(self, *args, **kwargs):
        return self.sampler.probe(*args, **kwargs)

    def sample(self, *args, **kwargs) -> torch.Tensor:
        return self.sampler.sample(*args, **kwargs, **self.known)


def _check_target(target: torch.Tensor | None, expected: tuple[int, ...], what: str) -> None:
    if target is None or tuple(target.shape) != expected:
        got = None if target is None else tuple(target.shape)
        raise ValueError(f"{what} of shape {expected}, got {got}")
