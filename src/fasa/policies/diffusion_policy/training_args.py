"""What `fasa train` is asked (:class:`TrainArgs`, the whole command line) and the policy classes it
builds (:data:`POLICY_CLASSES`): pure Python, no torch, so the command line reads it without loading torch.
:mod:`fasa.policies.diffusion_policy.training` trains to it; :mod:`fasa.train` runs the steps.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from fasa.data.demos import demo_dir, rgb_demo_dir
from fasa.data.store import DEFAULT_ROOT
from fasa.errors import UsageError

STATE_FILE = "state.safetensors"

POLICY_CLASSES: dict[str, dict] = {
    "unet": {},
    "dit": {
        "denoiser": "dit",
        "objective": "ddpm",
        "prediction_type": "sample",
        "beta_schedule": "squaredcos_cap_v2",
        "num_train_timesteps": 1000,
        "sampler": "dpm",
        "num_inference_steps": 5,
    },
    "flow": {"denoiser": "dit", "objective": "flow", "sampler": "euler", "num_inference_steps": 10},
}
"""The DiffusionPolicyConfig fields each ``--policy-class`` sets (``unet``: the defaults, Chi et
al.'s U-Net predicting the noise, 100 DDPM steps). ``dit`` follows RDT's diffusion recipe: the
clean sample predicted, the squaredcos_cap_v2 schedule over 1000 train timesteps, DPM-Solver++
at RDT's own 5 steps (RDT does not clip; here the chunk and DPM-Solver's x0 stay in the
actions' [-1, 1], as for the U-Net).
``flow`` follows pi0 / Evo-1: the transformer as the action head, velocity predicted, Euler
steps (K = 10)."""


RECIPES: dict[str, dict] = {
    "first": {
        "action_norm": "none",
        "obs_norm": "zscore",
        "batch_size": 128,
        "grad_clip": 0.0,
        "adam_betas": (0.9, 0.999),
        "ema": True,
        "step_embed_dim": 64,
    },
    "lerobot": {
        "action_norm": "minmax",
        "obs_norm": "minmax",
        "batch_size": 64,
        "grad_clip": 10.0,
        "adam_betas": (0.95, 0.999),
        "ema": False,
        "step_embed_dim": 128,
    },
}
"""The training choices each ``--recipe`` sets (any switch given on its own overrides its recipe's).
``first``: the project's first recipe, which trained the shipped checkpoints (raw actions, z-scored state,
batch 128, no clipping, torch's AdamW betas, an EMA export, a 64-wide step embedding). ``lerobot``: LeRobot
0.4.4's Diffusion Policy choices that differ from it (read from its DiffusionConfig and its own training run
on the same demonstrations); in this project's trainer they raised PickCube's success at DDIM K = 16 from the
first recipe's, measured in docs/recipe.md. The rest (U-Net widths, kernel, groups, horizons, DDPM with
clipping, lr 1e-4, cosine with 500 warm-up steps, weight decay 1e-6) is the same in both."""
RECIPE_KEYS = tuple(RECIPES["first"])
DEFAULT_RECIPE = "lerobot"
LEGACY_RECIPE = "first"
"""What a run folder written before ``--recipe`` existed was trained with: it resumes with it."""


@dataclass(frozen=True)
class TrainArgs:
    """Train a Diffusion Policy (state-based, or visuomotor with --obs-mode rgb) for one task, or one
    multi-task state policy for a suite (--task MT10: Meta-World's ten, a task one-hot in the condition)."""

    task: str = "PickCube-v1"
    """The task whose demonstrations to train on (a ManiSkill3 env id or a Meta-World task), or a suite (MT10)."""
    demos: Path = DEFAULT_ROOT
    """Root folder of `fasa data` (demonstrations are read from DEMOS/TASK, a suite's from each DEMOS/TASK)."""
    out: Path | None = None
    """Run folder; default runs/train/TASK."""
    num_demos: int | None = None
    """Train on the first N demonstrations only (of each task for a suite; default: all)."""
    iterations: int = 8000
    """Optimizer steps."""
    batch_size: int | None = None
    """Windows per step; default the recipe's (first: 128, lerobot: 64)."""
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup: int = 500
    """Linear learning-rate warm-up steps before the cosine decay."""
    ema_power: float = 0.75
    """EMA decay after n steps: min(ema_max, 1 - (1 + n) ** -ema_power)."""
    ema_max: float = 0.9999
    policy_class: str = "unet"
    """unet (Diffusion Policy: ConditionalUnet1D, DDPM, K = 100), dit (RDT-style diffusion
    transformer: DDPM predicting the clean sample, DPM-Solver++, K = 5) or flow (the transformer
    trained by flow matching, Euler, K = 10); the options below override the class's preset."""
    denoiser: str | None = None
    """unet1d or dit; default the policy class's (flow on the U-Net: --policy-class flow --denoiser unet1d)."""
    sampler: str | None = None
    """The policy's own sampler (its baseline's): ddpm, ddim or dpm for a diffusion class, euler for flow;
    default the class's."""
    base_steps: int | None = None
    """K, the policy's own step count with its sampler; default the class's (100, 5, 10)."""
    prediction_type: str | None = None
    """Diffusion classes: epsilon or sample; default the class's (unet: epsilon, dit: sample)."""
    down_dims: tuple[int, ...] = (64, 128, 256)
    """U-Net channel widths (64, 128, 256 is ManiSkill3's baseline)."""
    dit_width: int = 128
    """Transformer token width (dit and flow)."""
    dit_depth: int = 4
    """Transformer blocks."""
    dit_heads: int = 4
    """Attention heads."""
    flow_time_alpha: float = 1.5
    """flow: training times t = 0.001 + 0.999 * Beta(ALPHA, 1) (pi0's 1.5 weights the noisy end; 1.0: uniform)."""
    obs_mode: str = "state"
    """state, or rgb: a visuomotor policy on the camera frames of `fasa data --obs-mode rgb`
    (its conv encoder trains with the denoiser; use a smaller --batch-size, e.g. 64)."""
    image_size: int = 64
    """Camera size of the rgb demonstrations (read from DEMOS/TASK/rgbSIZE)."""
    random_shift: int = 0
    """rgb only: shift each training sample's frames by up to this many pixels (4 is DrQ's
    setting for 84x84; 0 = none, as the first rgb run had)."""
    vision_feature_dim: int = 256
    """Width of an rgb policy's image feature (ManiSkill3's baseline: 256). The denoiser's
    FiLM layers, and so the checkpoint, grow with it."""
    encoder_keypoints: int = 0
    """rgb only: pool the encoder's last map with a spatial softmax of this many keypoints
    instead of flattening it (0, ManiSkill3's baseline). A keypoint moves with an object by
    construction, where a flattened map must learn each position from the demonstrations."""
    privileged_weight: float = 1.0
    """rgb only: weight of an auxiliary loss in which a linear head regresses the simulator's
    object, goal and tool poses (the state demonstrations' non-proprio part) from each frame's
    feature, so the encoder learns where things are; 0 = none, as the first rgb run had.
    Sampling never uses the head."""
    from_state_policy: Path | None = None
    """rgb only: build the visuomotor policy on this trained state policy of the same task
    (e.g. checkpoints/PickCube-v1): its denoiser stays frozen and conditions on the state it
    was trained on, whose camera-only dims (the object's pose) a linear head estimates from the
    encoder's feature and the rgb state. Only the encoder and head train, on the simulator's
    state as the target (the denoiser is not in the step)."""
    recipe: str = DEFAULT_RECIPE
    """lerobot (LeRobot's Diffusion Policy choices) or first (the project's first recipe, which trained the
    shipped checkpoints): sets the six switches below and --batch-size, each of which overrides it when given."""
    action_norm: str | None = None
    """none: the denoiser samples the raw actions (first); minmax: each action dim's demonstration range is
    scaled onto the sampler's [-1, 1] (LeRobot's MIN_MAX), and back after sampling. Default the recipe's."""
    obs_norm: str | None = None
    """zscore: the state standardized by its mean and std (first); minmax: scaled onto [-1, 1] by its range
    (LeRobot's). Default the recipe's."""
    grad_clip: float | None = None
    """Clip the gradient's global norm to this before each step (lerobot: 10); 0 = no clipping (first)."""
    adam_betas: tuple[float, float] | None = None
    """AdamW's betas (first: torch's 0.9, 0.999; lerobot: 0.95, 0.999)."""
    ema: bool | None = None
    """Export an EMA of the weights (first, after Chi et al.); False exports the last step's weights (lerobot:
    LeRobot 0.4.4 keeps no EMA)."""
    step_embed_dim: int | None = None
    """Width of the denoiser's sinusoidal step embedding (first: 64, lerobot: 128)."""
    checkpoint_every: int = 250
    seed: int = 0
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise UsageError(f"TrainArgs.recipe must be one of {tuple(RECIPES)}, got {self.recipe=}")
        for key, value in RECIPES[self.recipe].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        object.__setattr__(self, "adam_betas", tuple(self.adam_betas))
        if self.iterations < 1:
            raise UsageError(f"TrainArgs.iterations must be >= 1, got {self.iterations=}")
        if self.batch_size < 1:
            raise UsageError(f"TrainArgs.batch_size must be >= 1, got {self.batch_size=}")
        if self.checkpoint_every < 1:
            raise UsageError(f"TrainArgs.checkpoint_every must be >= 1, got {self.checkpoint_every=}")
        if self.num_demos is not None and self.num_demos < 1:
            raise UsageError(f"TrainArgs.num_demos must be >= 1, got {self.num_demos=}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise UsageError(f"TrainArgs needs lr > 0 and weight_decay >= 0, got {self.lr=}, {self.weight_decay=}")
        if self.warmup < 0:
            raise UsageError(f"TrainArgs.warmup must be >= 0 steps, got {self.warmup=}")
        if self.ema_power <= 0:
            raise UsageError(f"TrainArgs.ema_power must be > 0, got {self.ema_power=}")
        if not 0 < self.ema_max < 1:
            raise UsageError(f"TrainArgs.ema_max must be in (0, 1), got {self.ema_max=}")
        if self.random_shift < 0:
            raise UsageError(f"TrainArgs.random_shift must be >= 0 pixels, got {self.random_shift=}")
        if self.action_norm not in ("none", "minmax") or self.obs_norm not in ("zscore", "minmax"):
            raise UsageError(
                f"TrainArgs needs action_norm in (none, minmax) and obs_norm in (zscore, minmax), "
                f"got {self.action_norm=}, {self.obs_norm=}"
            )
        if self.grad_clip < 0 or len(self.adam_betas) != 2 or not all(0 <= b < 1 for b in self.adam_betas):
            raise UsageError(
                f"TrainArgs needs grad_clip >= 0 and two adam_betas in [0, 1), "
                f"got {self.grad_clip=}, {self.adam_betas=}"
            )
        if self.privileged_weight < 0:
            raise UsageError(f"TrainArgs.privileged_weight must be >= 0, got {self.privileged_weight=}")
        if self.obs_mode not in ("state", "rgb"):
            raise UsageError(f"TrainArgs.obs_mode must be 'state' or 'rgb', got {self.obs_mode=}")
        if self.from_state_policy is not None and self.obs_mode != "rgb":
            raise UsageError(f"TrainArgs.from_state_policy builds an rgb policy; got {self.obs_mode=}")
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"TrainArgs.threads must be >= 1 (or unset), got {self.threads=}")
        if self.policy_class not in POLICY_CLASSES:
            raise UsageError(f"TrainArgs.policy_class must be one of {tuple(POLICY_CLASSES)}, got {self.policy_class=}")
        if self.denoiser is not None and self.denoiser not in ("unet1d", "dit"):
            raise UsageError(f"TrainArgs.denoiser must be 'unet1d' or 'dit', got {self.denoiser=}")
        if self.prediction_type is not None and POLICY_CLASSES[self.policy_class].get("objective") == "flow":
            raise UsageError(
                f"TrainArgs.prediction_type is for diffusion (flow predicts a velocity), got {self.prediction_type=}"
            )
        self._check_policy_fields()

    def _check_policy_fields(self) -> None:
        """The policy fields, checked by the config itself on placeholder shapes (before any data loads)."""
        from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig

        try:
            DiffusionPolicyConfig(obs_dim=64, act_dim=4, down_dims=self.down_dims, **self.policy_fields())
        except ValueError as error:
            raise UsageError(f"TrainArgs (--policy-class {self.policy_class}): {error}") from None

    def policy_fields(self) -> dict:
        """The DiffusionPolicyConfig fields of the policy class, with the overrides given.

        The transformer's and flow's own fields are set only where they are used, so a U-Net's
        config is the one the unet class has always written."""
        fields = dict(POLICY_CLASSES[self.policy_class])
        overrides = {
            "denoiser": self.denoiser,
            "sampler": self.sampler,
            "num_inference_steps": self.base_steps,
            "prediction_type": self.prediction_type,
        }
        fields |= {key: value for key, value in overrides.items() if value is not None}
        # set only where they differ from the config's defaults: a first-recipe config stays as it was
        recipe = {
            "action_normalization": (self.action_norm, "none"),
            "observation_normalization": (self.obs_norm, "zscore"),
            "diffusion_step_embed_dim": (self.step_embed_dim, 64),
        }
        fields |= {key: value for key, (value, default) in recipe.items() if value != default}
        if fields.get("denoiser") == "dit":
            fields |= {"dit_width": self.dit_width, "dit_depth": self.dit_depth, "dit_heads": self.dit_heads}
        if fields.get("objective") == "flow":
            fields["flow_time_alpha"] = self.flow_time_alpha
        return fields

    def recipe_record(self) -> dict:
        """The training choices that the recipe experiments vary (saved in the policy's training record)."""
        return {
            "recipe": self.recipe,
            "action_norm": self.action_norm,
            "obs_norm": self.obs_norm,
            "batch_size": self.batch_size,
            "grad_clip": self.grad_clip,
            "adam_betas": list(self.adam_betas),
            "ema": self.ema,
            "step_embed_dim": self.step_embed_dim,
            "lr": self.lr,
            "warmup": self.warmup,
        }

    def to_json(self) -> dict:
        """The args as args.json stores them (paths as strings, tuples as lists)."""
        return json.loads(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}))

    @property
    def name(self) -> str:
        """TASK, with -rgbSIZE for a visuomotor policy and -CLASS for a class other than unet:
        the run folder's name and the shipped checkpoint's."""
        name = self.task if self.obs_mode == "state" else f"{self.task}-rgb{self.image_size}"
        return name if self.policy_class == "unet" else f"{name}-{self.policy_class}"

    @property
    def run_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        return Path("runs/train") / self.name

    @property
    def demo_folder(self) -> Path:
        if self.obs_mode == "rgb":
            return rgb_demo_dir(self.demos, self.task, self.image_size)
        return demo_dir(self.demos, self.task)


RESUME_MAY_CHANGE = ("iterations", "threads", "checkpoint_every", "out", "demos", "recipe")
"""TrainArgs a resumed run may change: a longer run continues its cosine; the rest is bookkeeping (``recipe``
is a name: the choices it resolves to are compared one by one)."""
