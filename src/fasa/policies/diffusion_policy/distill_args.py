"""What `fasa distill` is asked (:class:`DistillArgs`, the whole command line): pure Python, no torch, so the
command line reads it without loading torch. :mod:`fasa.policies.diffusion_policy.distill` runs it.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from fasa.data.store import DEFAULT_ROOT
from fasa.errors import UsageError

STATE_FILE = "state.safetensors"
LOG_FILE = "distill_log.jsonl"
STUDENT_CALLS = (1, 2)
"""The denoiser calls a student is made for (its config's ``num_inference_steps``)."""


@dataclass(frozen=True)
class DistillArgs:
    """Distill a trained Diffusion Policy (the teacher) into a student of the same architecture that samples in
    one or two denoiser calls: consistency distillation along the teacher's ODE, on the teacher's own
    demonstration windows."""

    teacher: Path
    """The teacher: a fasa diffusion_policy checkpoint folder (e.g. checkpoints/PickCube-v1)."""
    demos: Path | None = None
    """Root folder of `fasa data` holding the teacher's demonstrations (DEMOS/TASK); default the --root of the
    teacher's manifest data command, else data/demos. They must be the teacher's (same planner seeds)."""
    num_demos: int | None = None
    """Distill on the first N of the teacher's demonstrations; default all it was trained on."""
    out: Path | None = None
    """Run folder (the student is exported to OUT/policy); default runs/distill/TEACHER-NAME."""
    iterations: int = 3000
    """Optimizer steps."""
    batch_size: int | None = None
    """Windows per step; default the teacher's."""
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup: int = 100
    """Linear learning-rate warm-up steps before the cosine decay."""
    grad_clip: float | None = None
    """Clip the gradient's global norm to this before each step; 0 = none; default the teacher's recipe's."""
    ode_steps: int = 10
    """N: the teacher's ODE is cut into N steps of its solver (DDIM or Euler), and the student made consistent
    on their N + 1 points. A coarse grid carries the boundary condition from the clean end to the noise in few
    hops, and the teachers' DDIM and Euler keep their success (`fasa tune`) at far fewer steps than a diffusion
    schedule's timesteps; a finer grid makes each teacher step more exact but the consistency slower to reach
    the noisy end. A diffusion teacher's
    num_train_timesteps must be a multiple of N; an even N puts the 2-call schedule's midpoint on the grid."""
    target_decay: float = 0.95
    """EMA decay of the target network, the copy of the student that gives the consistency target."""
    calls: int = 1
    """The student's own step count, written into its config: 1 or 2 denoiser calls."""
    checkpoint_every: int = 250
    """Steps between two saves of the resumable state."""
    log_every: int = 25
    """Steps between two lines of the loss log (OUT/distill_log.jsonl)."""
    seed: int = 0
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "teacher", Path(self.teacher))
        if not (self.teacher / "config.json").is_file():
            raise UsageError(f"DistillArgs.teacher: {self.teacher} is not a fasa checkpoint folder (no config.json)")
        if self.iterations < 1:
            raise UsageError(f"DistillArgs.iterations must be >= 1, got {self.iterations=}")
        if self.batch_size is not None and self.batch_size < 1:
            raise UsageError(f"DistillArgs.batch_size must be >= 1, got {self.batch_size=}")
        if self.num_demos is not None and self.num_demos < 1:
            raise UsageError(f"DistillArgs.num_demos must be >= 1, got {self.num_demos=}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise UsageError(f"DistillArgs needs lr > 0 and weight_decay >= 0, got {self.lr=}, {self.weight_decay=}")
        if self.warmup < 0:
            raise UsageError(f"DistillArgs.warmup must be >= 0 steps, got {self.warmup=}")
        if self.grad_clip is not None and self.grad_clip < 0:
            raise UsageError(f"DistillArgs.grad_clip must be >= 0, got {self.grad_clip=}")
        if self.ode_steps < 1:
            raise UsageError(f"DistillArgs.ode_steps must be >= 1, got {self.ode_steps=}")
        if not 0 <= self.target_decay < 1:
            raise UsageError(f"DistillArgs.target_decay must be in [0, 1), got {self.target_decay=}")
        if self.calls not in STUDENT_CALLS:
            raise UsageError(f"DistillArgs.calls must be one of {STUDENT_CALLS}, got {self.calls=}")
        if self.checkpoint_every < 1 or self.log_every < 1:
            raise UsageError(
                f"DistillArgs needs checkpoint_every >= 1 and log_every >= 1, "
                f"got {self.checkpoint_every=}, {self.log_every=}"
            )
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"DistillArgs.threads must be >= 1 (or unset), got {self.threads=}")

    @property
    def run_dir(self) -> Path:
        return Path(self.out) if self.out is not None else Path("runs/distill") / self.teacher.name

    def demos_root(self) -> Path:
        """Where the teacher's demonstrations are: --demos, else the --root its manifest's data command names (the
        shipped policies record the set they were trained on there), else `fasa data`'s default."""
        if self.demos is not None:
            return Path(self.demos)
        manifest = self.teacher / "manifest.json"
        if manifest.is_file():
            try:
                words = shlex.split(json.loads(manifest.read_text()).get("commands", {}).get("data", ""))
            except (json.JSONDecodeError, AttributeError, ValueError):
                words = []
            if "--root" in words[:-1]:
                return Path(words[words.index("--root") + 1])
        return DEFAULT_ROOT

    def to_json(self) -> dict:
        """The args as args.json stores them (paths as strings)."""
        return json.loads(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}))

    def command(self) -> str:
        """The `fasa distill` command line that asks for these args (the options that differ from the defaults)."""
        words = ["fasa", "distill"]
        for spec in fields(self):
            value = getattr(self, spec.name)
            if (spec.name == "teacher" or value != spec.default) and value is not None:
                words += [f"--{spec.name.replace('_', '-')}", str(value)]
        return shlex.join(words)


RESUME_MAY_CHANGE = ("iterations", "threads", "checkpoint_every", "log_every", "out", "demos")
"""DistillArgs a resumed run may change: a longer run continues its cosine; the rest is bookkeeping."""


__all__ = ["LOG_FILE", "RESUME_MAY_CHANGE", "STATE_FILE", "STUDENT_CALLS", "DistillArgs"]
