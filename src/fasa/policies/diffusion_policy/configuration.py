"""Configuration of a Diffusion Policy family member (pure Python, no torch)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
"""Noise schedules the diffusers schedulers share."""

ACTION_NORMALIZATIONS = ("none", "minmax")
"""How a policy maps actions into the sampler's [-1, 1]: ``none`` feeds them raw (the first
recipe), ``minmax`` scales each dim's demonstration range onto [-1, 1] (LeRobot's ``MIN_MAX``)."""
OBSERVATION_NORMALIZATIONS = ("zscore", "minmax")
"""How a policy's state is normalized: ``zscore`` by its mean and std, ``minmax`` onto [-1, 1] by
its range (LeRobot's ``MIN_MAX``). Both are an affine map per dim, stored the same way."""
RECIPE_FIELDS = {"action_normalization": "none", "observation_normalization": "zscore"}
"""Fields a config saves only when they differ from these values, so the checkpoints written
before the fields existed keep their config.json as it was."""


@dataclass(frozen=True)
class ObjectiveKind:
    """What the command line needs to know of an objective without loading torch."""

    samplers: tuple[str, ...]
    """The sampler names its ``sampler()`` takes."""
    bounded_steps: bool
    """True where a sampler's step count is bounded by ``num_train_timesteps`` (a discrete noise
    schedule); False for a continuous-time objective, which any step count integrates."""


OBJECTIVE_KINDS: dict[str, ObjectiveKind] = {
    "ddpm": ObjectiveKind(samplers=("ddpm", "ddim", "dpm"), bounded_steps=True),
    "flow": ObjectiveKind(samplers=("euler",), bounded_steps=False),
}
"""The built-in objectives by their registry names (the objective classes read their sampler
names from here: one table, which `fasa eval` checks a policy's sampler against before torch loads)."""

SAMPLERS: tuple[str, ...] = tuple(dict.fromkeys(name for kind in OBJECTIVE_KINDS.values() for name in kind.samplers))
"""Every sampler name some built-in objective takes."""


@dataclass
class DiffusionPolicyConfig:
    """Shapes, network and noise schedule of a Diffusion Policy, state-based or visuomotor.

    The state vector's first ``2 * num_joints`` entries are the joint positions then
    velocities (``obs["agent"]``). Without ``image_size`` the state is ManiSkill3's flat
    ``state`` observation and its rest (object, goal, tool-centre poses) is what FASA reads
    as the policy's "visual" feature. With ``image_size`` the policy also sees the camera
    frame through a conv encoder, and FASA's visual feature is that encoder's output.
    """

    obs_dim: int
    act_dim: int
    obs_horizon: int = 2
    pred_horizon: int = 16
    act_horizon: int = 8
    num_joints: int = 9
    """Joint positions ``obs[:num_joints]`` and velocities ``obs[num_joints:2*num_joints]``."""
    denoiser: str = "unet1d"
    """The network, by its name in :data:`fasa.policies.diffusion_policy.registry.DENOISERS`:
    ``unet1d`` (Chi et al.'s ConditionalUnet1D) or ``dit`` (an RDT-style diffusion transformer)."""
    down_dims: tuple[int, ...] = (64, 128, 256)
    """unet1d only (as are kernel_size and n_groups)."""
    diffusion_step_embed_dim: int = 64
    """Width of the sinusoidal step embedding (both denoisers)."""
    kernel_size: int = 5
    n_groups: int = 8
    dit_width: int = 128
    """dit only: the token width (as are dit_depth, dit_heads and dit_mlp_ratio)."""
    dit_depth: int = 4
    """dit: transformer blocks."""
    dit_heads: int = 4
    """dit: attention heads (dit_width must be divisible by them)."""
    dit_mlp_ratio: int = 4
    """dit: the MLP's hidden width over dit_width."""
    objective: str = "ddpm"
    """What the network learns and how it is sampled, by its name in
    :data:`fasa.policies.diffusion_policy.registry.OBJECTIVES`: ``ddpm`` (denoising diffusion)
    or ``flow`` (flow matching)."""
    num_train_timesteps: int = 100
    """ddpm only (as are beta_schedule and prediction_type): the noise schedule's levels."""
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    """Clamp the sampled chunk to [-1, 1], the range of the controller's actions (the ddpm
    samplers also clip their x0 estimates in the loop)."""
    flow_time_alpha: float = 1.5
    """flow only: training times are t = 0.001 + 0.999 * Beta(flow_time_alpha, 1), as pi0 draws
    them (1.5: weighted toward the noisy end, t = 1); 1.0 draws t uniformly."""
    sampler: str = "ddpm"
    """The policy's own sampler (one of its objective's), with which ``num_inference_steps`` is its baseline."""
    num_inference_steps: int = 100
    """K: the policy's own fixed step count (the baseline FASA is compared with)."""
    delta_action_dims: int = 3
    """Leading action dims that are deltas (pd_ee_delta_pos): padded with 0 past a demo's end."""
    image_size: int | None = None
    """Camera frames of image_size x image_size RGB (None: a state policy)."""
    vision_feature_dim: int = 256
    """Width of the image encoder's output (ManiSkill3's RGB baseline: 256)."""
    encoder_channels: tuple[int, ...] = (16, 32, 64, 128)
    """Channels of the encoder's 3x3 conv + 2x2 max-pool stages."""
    encoder_keypoints: int = 0
    """0: the encoder flattens its last map into the feature's linear layer (ManiSkill3's
    baseline); > 0: a spatial softmax of this many keypoints replaces the flatten."""
    privileged_dim: int = 0
    """Visuomotor only: width of the simulator state that a linear head regresses from each
    frame's feature while training (an auxiliary loss that teaches the encoder where the
    objects are); 0 = no head. Sampling never uses it."""
    state_completion: tuple[int, ...] | None = None
    """Visuomotor only: condition the denoiser on a completed state instead of [feature, state].
    One entry per dim of that state (a state policy's observation layout): the index of the rgb
    state dim it copies, -1 where a linear head estimates it from the frame's feature and the
    rgb state (the object pose the camera shows), or -2 where it is a fixed linear function of
    the rgb state and the -1 dims (e.g. the tool-to-object vector; weights in the checkpoint).
    Lets a state policy's trained denoiser serve an rgb policy: only the encoder and the head
    learn (`fasa train --from-state-policy`)."""
    task_embedding: str | None = None
    """``"onehot"``: a multi-task policy, whose state ends with the task's one-hot among ``tasks``
    (the env adapter appends it; it conditions the denoiser and is kept out of FASA's visual
    feature, where a constant block would only pull every cosine toward 1). None: one task."""
    tasks: tuple[str, ...] = ()
    """The tasks of a ``task_embedding="onehot"`` policy, in the one-hot's order."""
    action_normalization: str = "none"
    """One of :data:`ACTION_NORMALIZATIONS`: with ``minmax`` the denoiser works on actions scaled
    into [-1, 1] by the demonstrations' range (``clip_sample`` then clips to that range), and
    the sampled chunk is mapped back before it is returned."""
    observation_normalization: str = "zscore"
    """One of :data:`OBSERVATION_NORMALIZATIONS`: the statistics the state normalizer is fit with
    (the record of how it was trained; inference applies the stored affine map either way)."""
    extra: dict = field(default_factory=dict)
    """Free-form notes saved with the config."""

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        self.tasks = tuple(str(t) for t in self.tasks)
        if self.action_normalization not in ACTION_NORMALIZATIONS:
            raise ValueError(
                f"action_normalization must be one of {ACTION_NORMALIZATIONS}, got {self.action_normalization=}"
            )
        if self.observation_normalization not in OBSERVATION_NORMALIZATIONS:
            raise ValueError(
                f"observation_normalization must be one of {OBSERVATION_NORMALIZATIONS}, "
                f"got {self.observation_normalization=}"
            )
        if self.task_embedding not in (None, "onehot"):
            raise ValueError(f"task_embedding must be None or 'onehot', got {self.task_embedding=}")
        if (self.task_embedding is None) != (not self.tasks):
            raise ValueError(f"task_embedding='onehot' needs its tasks (and only it), got {self.task_embedding=}")
        if self.tasks and (self.image_size is not None or self.obs_dim - len(self.tasks) <= 2 * self.num_joints):
            raise ValueError(f"a task one-hot ends a state policy's state, got {self.image_size=}, {self.obs_dim=}")
        for name in ("denoiser", "objective"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"{name} must be a registry name, got {getattr(self, name)!r}")
        if self.num_joints < 1:
            raise ValueError(f"num_joints must be >= 1, got {self.num_joints=}")
        if self.denoiser == "unet1d":
            self._check_unet()
        elif self.denoiser == "dit":
            self._check_dit()
        kind = OBJECTIVE_KINDS.get(self.objective)
        if kind is not None and self.sampler not in kind.samplers:
            raise ValueError(
                f"sampler must be one of {kind.samplers} for the {self.objective!r} objective, got {self.sampler=}"
            )
        if not self.flow_time_alpha > 0:
            raise ValueError(f"flow_time_alpha must be > 0 (1.0: uniform times), got {self.flow_time_alpha=}")
        if self.diffusion_step_embed_dim < 4 or self.diffusion_step_embed_dim % 2:
            raise ValueError(f"diffusion_step_embed_dim must be even and >= 4, got {self.diffusion_step_embed_dim=}")
        if self.num_train_timesteps < 1:
            raise ValueError(f"num_train_timesteps must be >= 1, got {self.num_train_timesteps=}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule=}")
        if not 0 <= self.delta_action_dims <= self.act_dim:
            raise ValueError(f"need 0 <= delta_action_dims <= act_dim, got {self.delta_action_dims=}, {self.act_dim=}")
        if not self.encoder_channels or min(self.encoder_channels) < 1:
            raise ValueError(f"encoder_channels must be positive channel widths, got {self.encoder_channels=}")
        if self.image_size is not None:
            stages = len(self.encoder_channels)
            if self.image_size < 2**stages or self.image_size % 2**stages:
                raise ValueError(
                    f"image_size must be a multiple of {2**stages} for {self.encoder_channels=}, got {self.image_size=}"
                )
            if self.encoder_keypoints < 0:
                raise ValueError(f"encoder_keypoints must be >= 0, got {self.encoder_keypoints=}")
            if self.vision_feature_dim < 1:
                raise ValueError(f"vision_feature_dim must be >= 1, got {self.vision_feature_dim=}")
        if self.state_completion is not None:
            self.state_completion = tuple(int(i) for i in self.state_completion)
            if self.image_size is None or self.privileged_dim:
                raise ValueError(
                    "state_completion needs a visuomotor policy without a privileged head, "
                    f"got {self.image_size=}, {self.privileged_dim=}"
                )
            if any(not -2 <= i < self.obs_dim for i in self.state_completion) or not self.estimated_dims:
                raise ValueError(
                    f"state_completion entries must be -1 (estimated, at least one), -2 (derived) or rgb state dims "
                    f"0..{self.obs_dim - 1}, got {self.state_completion=}"
                )
            if list(self.state_completion[: 2 * self.num_joints]) != list(range(2 * self.num_joints)):
                raise ValueError(
                    f"state_completion must copy the {2 * self.num_joints} proprio dims first, "
                    f"got {self.state_completion[: 2 * self.num_joints]}"
                )
        if self.privileged_dim < 0 or (self.privileged_dim and self.image_size is None):
            raise ValueError(
                "privileged_dim must be 0, or > 0 for a visuomotor policy, "
                f"got {self.privileged_dim=}, {self.image_size=}"
            )
        if self.obs_dim <= 2 * self.num_joints:
            raise ValueError(
                f"obs_dim must exceed the {2 * self.num_joints} proprio entries, "
                f"got {self.obs_dim=}, {self.num_joints=}"
            )
        if self.act_dim < 1:
            raise ValueError(f"act_dim must be >= 1, got {self.act_dim=}")
        if not 1 <= self.obs_horizon <= self.pred_horizon:
            raise ValueError(f"need 1 <= obs_horizon <= pred_horizon, got {self.obs_horizon=}, {self.pred_horizon=}")
        if not 1 <= self.act_horizon <= self.pred_horizon - self.obs_horizon + 1:
            raise ValueError(
                f"act_horizon must fit after the observed steps, got {self.act_horizon=} "
                f"with {self.obs_horizon=}, {self.pred_horizon=}"
            )
        if self.denoiser == "unet1d":
            # Three down blocks halve the horizon twice (the last block does not downsample).
            factor = 2 ** (len(self.down_dims) - 1)
            if self.pred_horizon % factor:
                raise ValueError(
                    f"pred_horizon must be divisible by {factor} for {self.down_dims=}, got {self.pred_horizon=}"
                )
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type=}")
        if self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {self.num_inference_steps=}")
        if self.max_steps is not None and self.num_inference_steps > self.max_steps:
            raise ValueError(
                f"need 1 <= num_inference_steps <= num_train_timesteps, got {self.num_inference_steps=}, "
                f"{self.num_train_timesteps=}"
            )

    def _check_unet(self) -> None:
        if not self.down_dims or min(self.down_dims) < 1:
            raise ValueError(f"down_dims must be positive channel widths, got {self.down_dims=}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            # an odd kernel with padding kernel_size // 2 keeps the horizon's length
            raise ValueError(f"kernel_size must be odd and >= 1, got {self.kernel_size=}")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"every down_dim must be divisible by n_groups, got {self.down_dims=}, {self.n_groups=}")

    def _check_dit(self) -> None:
        if self.dit_depth < 1 or self.dit_heads < 1 or self.dit_mlp_ratio < 1:
            raise ValueError(
                f"dit_depth, dit_heads and dit_mlp_ratio must be >= 1, got {self.dit_depth=}, {self.dit_heads=}, "
                f"{self.dit_mlp_ratio=}"
            )
        if self.dit_width < 1 or self.dit_width % self.dit_heads:
            raise ValueError(f"dit_width must be a multiple of dit_heads, got {self.dit_width=}, {self.dit_heads=}")

    @property
    def max_steps(self) -> int | None:
        """The most steps a sampler may take: num_train_timesteps for a discrete noise schedule,
        None (no bound) for a continuous-time objective such as flow matching."""
        kind = OBJECTIVE_KINDS.get(self.objective)
        return None if kind is not None and not kind.bounded_steps else self.num_train_timesteps

    @property
    def uses_images(self) -> bool:
        return self.image_size is not None

    @property
    def estimated_dims(self) -> int:
        """Completed-state dims the head estimates (0 without state_completion)."""
        return sum(1 for i in self.state_completion or () if i == -1)

    @property
    def derived_dims(self) -> int:
        """Completed-state dims derived linearly from the rgb state and the estimated dims."""
        return sum(1 for i in self.state_completion or () if i == -2)

    @property
    def frame_dim(self) -> int:
        """Condition entries per observed frame: the state, plus the image feature, or the completed state."""
        if self.state_completion is not None:
            return len(self.state_completion)
        return self.obs_dim + (self.vision_feature_dim if self.uses_images else 0)

    @property
    def global_cond_dim(self) -> int:
        return self.obs_horizon * self.frame_dim

    @property
    def task_dims(self) -> int:
        """Trailing state entries that are the task one-hot (0 for a single-task policy)."""
        return len(self.tasks)

    def to_dict(self) -> dict:
        data = asdict(self)
        data["down_dims"] = list(self.down_dims)
        data["encoder_channels"] = list(self.encoder_channels)
        if self.task_embedding is None:  # a single-task config is saved as before the fields existed
            del data["task_embedding"], data["tasks"]
        else:
            data["tasks"] = list(self.tasks)
        if self.state_completion is not None:
            data["state_completion"] = list(self.state_completion)
        for name, default in RECIPE_FIELDS.items():
            if data[name] == default:
                del data[name]
        return data

    @classmethod
    def from_dict(cls, data: dict) -> DiffusionPolicyConfig:
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"DiffusionPolicyConfig got unknown fields {sorted(unknown)}")
        return cls(**data)
