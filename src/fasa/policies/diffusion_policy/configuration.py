"""Configuration of the reference Diffusion Policy (pure Python, no torch)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class DiffusionPolicyConfig:
    """Shapes, network and noise schedule of a state-based Diffusion Policy.

    The observation is ManiSkill3's flat ``state`` vector, whose first ``2 * num_joints``
    entries are the joint positions then velocities (``obs["agent"]``); the rest is the
    world (object, goal, tool-centre poses), which FASA reads as the policy's "visual" feature.
    """

    obs_dim: int
    act_dim: int
    obs_horizon: int = 2
    pred_horizon: int = 16
    act_horizon: int = 8
    num_joints: int = 9
    """Joint positions ``obs[:num_joints]`` and velocities ``obs[num_joints:2*num_joints]``."""
    down_dims: tuple[int, ...] = (64, 128, 256)
    diffusion_step_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    num_inference_steps: int = 100
    """K: the policy's own fixed step count (the baseline FASA is compared with)."""
    delta_action_dims: int = 3
    """Leading action dims that are deltas (pd_ee_delta_pos): padded with 0 past a demo's end."""
    extra: dict = field(default_factory=dict)
    """Free-form notes saved with the config."""

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)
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
        # Three down blocks halve the horizon twice (the last block does not downsample).
        factor = 2 ** (len(self.down_dims) - 1)
        if self.pred_horizon % factor:
            raise ValueError(
                f"pred_horizon must be divisible by {factor} for {self.down_dims=}, got {self.pred_horizon=}"
            )
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"every down_dim must be divisible by n_groups, got {self.down_dims=}, {self.n_groups=}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type=}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"need 1 <= num_inference_steps <= num_train_timesteps, got {self.num_inference_steps=}, "
                f"{self.num_train_timesteps=}"
            )

    def to_dict(self) -> dict:
        data = asdict(self)
        data["down_dims"] = list(self.down_dims)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> DiffusionPolicyConfig:
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"DiffusionPolicyConfig got unknown fields {sorted(unknown)}")
        return cls(**data)
