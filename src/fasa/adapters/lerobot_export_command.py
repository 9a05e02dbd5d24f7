"""`fasa export-lerobot` (a task's demonstrations as a local LeRobot dataset): its arguments and run, beside the
exporter (:mod:`fasa.adapters.lerobot_dataset`); heavy imports happen when it runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError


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


__all__ = ["ExportLeRobotArgs", "export_lerobot"]
