"""`fasa data` (motion-planned or scripted demonstrations, converted for training) and `fasa export-lerobot`
(a task's demonstrations as a local LeRobot dataset): their arguments and runs; heavy imports happen when they
run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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
    root: Path = Path("data/demos")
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


@dataclass(frozen=True)
class ExportLeRobotArgs:
    """Convert a task's demonstrations (`fasa data`'s) to a local LeRobot dataset (LeRobot 0.4's v3.0 format, no hub).

    Runs in LeRobot's venv: `make lerobot-sim`, then `.venv-lerobot/bin/fasa export-lerobot ...`. Frame t of an episode
    is (state observation t, action t); observation.state is the robot's joint positions and velocities (the first
    --proprio-dims entries of the state), observation.environment_state the rest (object and goal poses), action the
    pd_ee_delta_pos action. OUT/meta/fasa_export.json records what was exported. Train on it with
    `lerobot-train --dataset.repo_id=REPO_ID --dataset.root=OUT ...` (scripts/lerobot_train.sh).
    """

    task: str = "PickCube-v1"
    demos: Path = Path("data/demos")
    """The demonstrations' root (DEMOS/TASK, as `fasa data --root` made it)."""
    out: Path | None = None
    """The dataset's folder; default data/lerobot/TASK."""
    repo_id: str | None = None
    """The dataset's name for LeRobot (only a name: nothing is pushed); default local/TASK."""
    fps: int = 20
    """Frames per second (ManiSkill3's control frequency for these tasks)."""
    proprio_dims: int = 18
    """How many leading state entries are observation.state (ManiSkill3's Panda: 9 joint positions, 9 velocities)."""
    max_episodes: int | None = None
    """Export only the first N demonstrations (default all)."""
    overwrite: bool = False
    """Replace OUT if it exists."""

    def __post_init__(self) -> None:
        if self.fps < 1 or self.proprio_dims < 1 or (self.max_episodes is not None and self.max_episodes < 1):
            raise UsageError(
                f"need --fps >= 1, --proprio-dims >= 1 and --max-episodes >= 1, got {self.fps}, {self.proprio_dims}, "
                f"{self.max_episodes}"
            )

    @property
    def out_dir(self) -> Path:
        return self.out if self.out is not None else Path("data/lerobot") / self.task


def export_lerobot(args: ExportLeRobotArgs) -> None:
    from fasa.adapters.lerobot_dataset import export_demos

    summary = export_demos(
        args.task,
        args.demos,
        args.out_dir,
        repo_id=args.repo_id,
        fps=args.fps,
        proprio_dims=args.proprio_dims,
        max_episodes=args.max_episodes,
        overwrite=args.overwrite,
    )
    print(
        f"{args.task}: {summary['episodes']} episodes, {summary['frames']} frames -> {summary['root']} "
        f"(repo_id {summary['repo_id']}; what was exported: {summary['root']}/meta/fasa_export.json)"
    )


__all__ = ["DataArgs", "ExportLeRobotArgs", "data", "export_lerobot"]
