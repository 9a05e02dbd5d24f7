"""The project's demonstrations as a local LeRobot dataset (LeRobot 0.4.x, format v3.0), for LeRobot's own training.

    .venv-lerobot/bin/fasa export-lerobot --task PickCube-v1 --demos data/demos --out data/lerobot/PickCube-v1

Runs in LeRobot's venv (``make lerobot``; it needs ``h5py`` too, which ``make lerobot-sim`` brings). Nothing goes
to or comes from the Hugging Face hub: the dataset is written under ``--out`` and LeRobot reads it back with
``LeRobotDataset(repo_id, root=OUT)`` (``lerobot-train --dataset.repo_id=REPO_ID --dataset.root=OUT``).

Each demonstration (L actions, L + 1 state observations) becomes one episode of L frames: frame t holds the state
observation of step t and the action taken there (the last observation, after the last action, has no action and is
left out). The flat ManiSkill3 state is split in two features, because LeRobot's DiffusionPolicy wants either a
camera or an environment state beside the robot state:

- ``observation.state``: the robot's proprio, the first ``proprio_dims`` entries (ManiSkill3's Panda: 9 joint
  positions, then 9 joint velocities);
- ``observation.environment_state``: the rest (PickCube-v1: the grasp flag, the tool-centre pose, the goal, the
  cube's pose and two relative positions);
- ``action``: the ``pd_ee_delta_pos`` action (end-effector delta x, y, z and the gripper).

``meta/fasa_export.json`` records what was exported: the source set and its meta.json, the split, the names of
every dimension, the frame and episode counts.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from fasa.errors import UsageError

EXPORT_META = "fasa_export.json"
PANDA_JOINTS = 9
"""ManiSkill3's Panda: 7 arm joints and 2 finger joints; its state starts with their positions, then velocities."""
PROPRIO_DIMS = 2 * PANDA_JOINTS

ENV_STATE_NAMES = {
    # ManiSkill3 3.0.1 PickCube-v1 `state` observation after qpos and qvel (its _get_obs_extra, in order).
    "PickCube-v1": [
        "is_grasped",
        *(f"tcp_pose.{k}" for k in ("x", "y", "z", "qw", "qx", "qy", "qz")),
        *(f"goal_pos.{k}" for k in "xyz"),
        *(f"obj_pose.{k}" for k in ("x", "y", "z", "qw", "qx", "qy", "qz")),
        *(f"tcp_to_obj_pos.{k}" for k in "xyz"),
        *(f"obj_to_goal_pos.{k}" for k in "xyz"),
    ],
}
ACTION_NAMES = {"pd_ee_delta_pos": ["ee_dx", "ee_dy", "ee_dz", "gripper"]}
TASK_TEXT = {
    "PickCube-v1": "Grasp the red cube and move it to the goal position.",
    "PushCube-v1": "Push the cube to the goal region.",
    "StackCube-v1": "Stack the red cube on the green cube.",
}
FPS = 20
"""ManiSkill3's control frequency for these tasks (20 Hz)."""


def proprio_names(proprio_dims: int) -> list[str]:
    if proprio_dims == PROPRIO_DIMS:
        return [f"qpos.{i}" for i in range(PANDA_JOINTS)] + [f"qvel.{i}" for i in range(PANDA_JOINTS)]
    return [f"state.{i}" for i in range(proprio_dims)]


def features_for(task: str, state_dim: int, action_dim: int, proprio_dims: int = PROPRIO_DIMS) -> dict:
    """LeRobot's ``features`` of the export: the three float32 vectors, with a name for every dimension."""
    if not 0 < proprio_dims < state_dim:
        raise UsageError(
            f"--proprio-dims must lie in 1..{state_dim - 1} for a {state_dim}-dim state, got {proprio_dims}"
        )
    env_dims = state_dim - proprio_dims
    env_names = ENV_STATE_NAMES.get(task) if proprio_dims == PROPRIO_DIMS else None
    if env_names is None or len(env_names) != env_dims:
        env_names = [f"env.{i}" for i in range(env_dims)]
    action_names = ACTION_NAMES["pd_ee_delta_pos"] if action_dim == 4 else [f"action.{i}" for i in range(action_dim)]
    return {
        "observation.state": {"dtype": "float32", "shape": (proprio_dims,), "names": proprio_names(proprio_dims)},
        "observation.environment_state": {"dtype": "float32", "shape": (env_dims,), "names": env_names},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": action_names},
    }


def split_state(state: np.ndarray, proprio_dims: int = PROPRIO_DIMS) -> tuple[np.ndarray, np.ndarray]:
    """A flat state (..., D) as (observation.state, observation.environment_state), float32."""
    state = np.asarray(state, dtype=np.float32)
    return state[..., :proprio_dims], state[..., proprio_dims:]


def export_episodes(
    observations: list[np.ndarray],
    actions: list[np.ndarray],
    out: Path,
    *,
    task: str,
    repo_id: str,
    fps: int = FPS,
    proprio_dims: int = PROPRIO_DIMS,
    source: dict | None = None,
    overwrite: bool = False,
) -> dict:
    """Write the episodes (obs (L+1, D), actions (L, A) each) as a LeRobot dataset in ``out``; returns the summary."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as error:
        from fasa.adapters.lerobot import INSTALL_HINT

        raise UsageError(INSTALL_HINT) from error
    if not observations:
        raise UsageError("no episodes to export")
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise UsageError(f"{out} exists; remove it or pass --overwrite")
        shutil.rmtree(out)
    state_dim, action_dim = observations[0].shape[1], actions[0].shape[1]
    features = features_for(task, state_dim, action_dim, proprio_dims)
    text = TASK_TEXT.get(task, task)
    started = time.time()
    dataset = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=out, robot_type="panda", use_videos=False
    )
    lengths = []
    for obs, act in zip(observations, actions, strict=True):
        if obs.shape != (len(act) + 1, state_dim) or act.shape[1] != action_dim:
            raise ValueError(f"an episode has obs {obs.shape} and actions {act.shape}; expected (L+1, D) and (L, A)")
        state, env_state = split_state(obs[:-1], proprio_dims)
        act = np.asarray(act, dtype=np.float32)
        for t in range(len(act)):
            dataset.add_frame(
                {
                    "observation.state": state[t],
                    "observation.environment_state": env_state[t],
                    "action": act[t],
                    "task": text,
                }
            )
        dataset.save_episode()
        lengths.append(len(act))
    dataset.finalize()
    summary = {
        "repo_id": repo_id,
        "root": str(out),
        "task": task,
        "task_text": text,
        "fps": fps,
        "episodes": len(lengths),
        "frames": int(sum(lengths)),
        "episode_length": {"min": int(min(lengths)), "max": int(max(lengths)), "mean": float(np.mean(lengths))},
        "split": {
            "observation.state": f"state[:{proprio_dims}]",
            "observation.environment_state": f"state[{proprio_dims}:]",
            "action": "actions",
        },
        "features": {key: {**value, "shape": list(value["shape"])} for key, value in features.items()},
        "frame_rule": "frame t = (state observation t, action t); each episode's last observation has no action",
        "source": source or {},
        "wall_time_s": round(time.time() - started, 1),
    }
    (out / "meta" / EXPORT_META).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def export_demos(
    task: str,
    demos: Path,
    out: Path,
    *,
    repo_id: str | None = None,
    fps: int = FPS,
    proprio_dims: int = PROPRIO_DIMS,
    max_episodes: int | None = None,
    overwrite: bool = False,
) -> dict:
    """The finished demonstration set ``demos/TASK`` (``fasa data``'s) as a LeRobot dataset in ``out``."""
    from fasa.data.demos import demo_dir, load_demos

    folder = demo_dir(demos, task)
    observations, actions, meta = load_demos(folder)
    if max_episodes is not None:
        observations, actions = observations[:max_episodes], actions[:max_episodes]
    source = {"folder": str(folder), "file": meta.get("file"), "request": meta.get("request")}
    source |= {k: meta[k] for k in ("converted", "planning_failures", "conversion_failures") if k in meta}
    return export_episodes(
        observations,
        actions,
        out,
        task=task,
        repo_id=repo_id or f"local/{task}",
        fps=fps,
        proprio_dims=proprio_dims,
        source=source,
        overwrite=overwrite,
    )


__all__ = ["EXPORT_META", "FPS", "PROPRIO_DIMS", "export_demos", "export_episodes", "features_for", "split_state"]
