"""ManiSkill3 environments for FASA: the env factory and the feedback FASA reads from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasa.envs.vulkan import configure_vulkan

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
        raise ValueError(f"unknown task {env_id!r}; supported: {sorted(TASKS)}")
    return TASKS[env_id]


def make_env(
    env_id: str, obs_mode: str = "state", control_mode: str = CONTROL_MODE, max_episode_steps: int | None = None
):
    """A single CPU-physics ManiSkill3 env without rendering."""
    configure_vulkan()
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    spec = task_spec(env_id)
    return gym.make(
        env_id,
        obs_mode=obs_mode,
        control_mode=control_mode,
        render_backend="none",
        sim_backend="physx_cpu",
        max_episode_steps=max_episode_steps or spec.max_episode_steps,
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
