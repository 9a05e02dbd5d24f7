"""ManiSkill3 environments for FASA: the env factory and the feedback FASA reads from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasa.envs.vulkan import configure_vulkan
from fasa.errors import UsageError

FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger")


@dataclass(frozen=True)
class TaskSpec:
    env_id: str
    max_episode_steps: int
    """Evaluation horizon (ManiSkill3's DP baseline setting; demonstrations fit well inside it)."""


TASKS = {
    "PickCube-v1": TaskSpec("PickCube-v1", 100),
    "PushCube-v1": TaskSpec("PushCube-v1", 100),
    "StackCube-v1": TaskSpec("StackCube-v1", 200),
}

CONTROL_MODE = "pd_ee_delta_pos"


def task_spec(env_id: str) -> TaskSpec:
    if env_id not in TASKS:
        raise UsageError(f"unknown task {env_id!r}; supported: {sorted(TASKS)}")
    return TASKS[env_id]


CAMERA = "base_camera"
"""The camera an RGB policy sees (ManiSkill3's single default camera of these tasks)."""


def render_kwargs(image_size: int) -> dict:
    """gym.make options that render the camera at ``image_size`` x ``image_size`` on the CPU."""
    if image_size < 16:
        raise ValueError(f"image_size must be >= 16, got {image_size=}")
    return {"render_backend": "sapien_cpu", "sensor_configs": {"width": image_size, "height": image_size}}


def make_env(
    env_id: str,
    obs_mode: str = "state",
    control_mode: str = CONTROL_MODE,
    max_episode_steps: int | None = None,
    image_size: int | None = None,
):
    """A single CPU-physics ManiSkill3 env; ``obs_mode="rgb"`` renders ``image_size`` frames."""
    configure_vulkan()
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    spec = task_spec(env_id)
    if obs_mode == "rgb":
        if image_size is None:
            raise ValueError("obs_mode='rgb' needs an image_size")
        rendering = render_kwargs(image_size)
    elif obs_mode == "state":
        rendering = {"render_backend": "none"}
    else:
        raise ValueError(f"obs_mode must be 'state' or 'rgb', got {obs_mode=}")
    return gym.make(
        env_id,
        obs_mode=obs_mode,
        control_mode=control_mode,
        sim_backend="physx_cpu",
        max_episode_steps=max_episode_steps or spec.max_episode_steps,
        **rendering,
    )


def finger_forces(env) -> np.ndarray:
    """F_t: the net contact forces on the two finger links, concatenated to 6 numbers (newtons).

    Each finger is queried on its own: on the CPU backend a multi-link query sums them.
    """
    base = env.unwrapped
    links = base.agent.robot.links_map
    forces = [links[name].get_net_contact_forces().reshape(-1, 3)[0] for name in FINGER_LINKS]
    return np.concatenate([np.asarray(f, dtype=np.float64) for f in forces])


def flat_obs(obs) -> np.ndarray:
    """The state observation of a single env as a 1-D float array."""
    array = obs.cpu().numpy() if hasattr(obs, "cpu") else np.asarray(obs)
    return array.reshape(-1).astype(np.float32)


def _array(value) -> np.ndarray:
    return value.cpu().numpy() if hasattr(value, "cpu") else np.asarray(value)


def split_rgb_obs(obs) -> tuple[np.ndarray, np.ndarray]:
    """An ``rgb`` observation as (state, image): what ManiSkill3's RGB baselines feed a policy.

    state = agent qpos, qvel, then the ``extra`` entries (tool-centre pose, goal, grasp flag)
    in sorted key order, so that an env's dict and the replay tool's HDF5 group (which lists
    keys alphabetically) flatten alike; image = the camera's uint8 RGB frame. Works on one
    env step (leading batch dim 1) and on a whole recorded episode (leading time dim).
    """
    parts = [_array(obs["agent"]["qpos"]), _array(obs["agent"]["qvel"])]
    parts += [_array(obs["extra"][key]) for key in sorted(obs["extra"].keys())]
    rows = parts[0].shape[0]
    state = np.concatenate([part.reshape(rows, -1).astype(np.float32) for part in parts], axis=1)
    image = _array(obs["sensor_data"][CAMERA]["rgb"])
    if image.dtype != np.uint8 or image.ndim != 4 or image.shape[-1] != 3:
        raise ValueError(f"expected uint8 RGB frames (N, H, W, 3), got {image.dtype} {image.shape}")
    return state, image
