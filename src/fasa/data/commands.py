"""`fasa data` (motion-planned or scripted demonstrations, converted for training): its arguments and run; heavy
imports happen when it runs. `fasa export-lerobot` belongs to the LeRobot integration
(:mod:`fasa.adapters.lerobot_export_command`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.data.store import DEFAULT_ROOT
from fasa.errors import UsageError


@dataclass(frozen=True)
class DataArgs:
    """Generate motion-planned demonstrations and convert them to pd_ee_delta_pos / state (or rgb)."""

    tasks: tuple[str, ...] = ("PickCube-v1",)
    """ManiSkill3 env ids (PickCube-v1, PushCube-v1, StackCube-v1), motion-planned, or Meta-World MT10 tasks
    (pick-place-v3, ...), from their scripted experts; a suite name (MT10) stands for its tasks."""
    suite: str | None = None
    """A suite whose tasks to make instead of --tasks (MT10: Meta-World's ten)."""
    num_demos: int = 100
    """Successful demonstrations per task (ManiSkill3's DP baseline uses 100)."""
    root: Path = DEFAULT_ROOT
    """Where demonstrations go (ROOT/TASK); finished sets are reused."""
    start_seed: int = 0
    """First environment seed of the planner (evaluation seeds start at 1000)."""
    obs_mode: str = "state"
    """state, or rgb: the state set's plans converted again with the camera rendered
    (needs the state set first, which is made when missing); goes to ROOT/TASK/rgbSIZE."""
    image_size: int = 64
    """Camera width and height of rgb demonstrations."""

    def __post_init__(self) -> None:
        from fasa.envs.registry import SUITES, expand_tasks, task_family

        if self.suite is not None and self.suite not in SUITES:
            raise UsageError(f"unknown suite {self.suite!r}; supported: {sorted(SUITES)}")
        tasks = expand_tasks([self.suite] if self.suite is not None else self.tasks)
        object.__setattr__(self, "tasks", tuple(tasks))
        if self.obs_mode == "rgb" and any(task_family(t) != "maniskill" for t in tasks):
            raise UsageError("--obs-mode rgb is for ManiSkill3 tasks only (Meta-World demonstrations are state)")
        if self.obs_mode not in ("state", "rgb"):
            raise UsageError(f"--obs-mode must be state or rgb, got {self.obs_mode!r}")
        if self.num_demos < 1 or self.start_seed < 0 or self.image_size < 16:
            raise UsageError(
                f"need --num-demos >= 1, --start-seed >= 0 and --image-size >= 16, got {self.num_demos}, "
                f"{self.start_seed}, {self.image_size}"
            )


def data(args: DataArgs) -> None:
    from fasa.data.demos import generate_demos, generate_rgb_demos

    for task in args.tasks:
        generate_demos(task, args.num_demos, args.root, args.start_seed)
        if args.obs_mode == "rgb":
            generate_rgb_demos(task, args.root, args.image_size)


__all__ = ["DataArgs", "data"]
