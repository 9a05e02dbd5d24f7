"""ManiSkill3 environments for FASA: the env factory, the feedback FASA reads from them, and
:class:`ManiSkillAdapter`, the family's :class:`~fasa.envs.base.EnvAdapter`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasa.envs.base import EnvAdapter, Frame, Step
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


def reset_scene(env, seed: int):
    """Reset to env seed ``seed`` with the scene rebuilt, as if the env were new.

    A plain ``reset(seed=...)`` keeps the physics scene, whose solver state (contact caches,
    warm starts) leaks from one episode into the next; ``reconfigure`` builds a new one.
    """
    return env.reset(seed=seed, options={"reconfigure": True})


def frame_of(obs, uses_images: bool) -> Frame:
    """What the policy keeps of one env step: the state vector, or (state, camera frame)."""
    if not uses_images:
        return flat_obs(obs)
    state, image = split_rgb_obs(obs)
    return state[0], image[0]


class ManiSkillAdapter(EnvAdapter):
    """A ManiSkill3 gym env (from :func:`make_env`) behind :class:`~fasa.envs.base.EnvAdapter`.

    Exactly what the rollout did with the env before the interface existed (rollout 2): the
    scene rebuilt at every reset, the state (or state and camera frame) of each step, success
    when ``info["success"]`` is set, done when the env terminates or truncates, F_t from the
    finger links' net contact forces. ``env`` stays reachable for ManiSkill-specific checks.
    """

    family = "maniskill"

    def __init__(self, env, task: str | None = None, uses_images: bool | None = None) -> None:
        self.env = env
        base = env.unwrapped
        self.task = task or base.spec.id
        obs_mode = getattr(base, "obs_mode", "state")
        self.uses_images = obs_mode == "rgb" if uses_images is None else uses_images
        self.max_episode_steps = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps else 0
        self._frame: Frame | None = None

    @property
    def obs_dim(self) -> int:
        space = self.env.unwrapped.single_observation_space
        if not self.uses_images:
            return int(np.prod(space.shape))
        parts = [space["agent"]["qpos"], space["agent"]["qvel"], *space["extra"].values()]
        return int(sum(max(1, int(np.prod(part.shape))) for part in parts))

    @property
    def act_dim(self) -> int:
        return int(np.prod(self.env.unwrapped.single_action_space.shape))

    def reset(self, seed: int) -> Frame:
        obs, _ = reset_scene(self.env, seed)
        self._frame = frame_of(obs, self.uses_images)
        return self._frame

    def step(self, action: np.ndarray) -> Step:
        obs, _, terminated, truncated, info = self.env.step(action)
        self._frame = frame_of(obs, self.uses_images)
        success = bool(np.asarray(info["success"]).any())
        done = bool(np.asarray(terminated).any() or np.asarray(truncated).any())
        return Step(self._frame, success, done)

    def observation(self) -> Frame:
        if self._frame is None:
            raise RuntimeError("observation() before reset()")
        return self._frame

    def force(self) -> np.ndarray:
        return finger_forces(self.env)

    def qpos_qvel(self) -> tuple[np.ndarray, np.ndarray]:
        robot = self.env.unwrapped.agent.robot
        return _array(robot.get_qpos()).reshape(-1).astype(np.float64), _array(robot.get_qvel()).reshape(-1).astype(
            np.float64
        )

    def hold_action(self, last: np.ndarray | None = None) -> np.ndarray:
        """``pd_ee_delta_pos``'s hold: a zero end-effector delta (the controller's target is the pose the hand has
        now) and the gripper's absolute command kept: ``last``'s, or at an episode's start the command of the
        fingers' present opening (the controller maps [-1, 1] onto its joint range [lower, upper]; the tasks reset
        open, at 1)."""
        base = self.env.unwrapped
        mode = getattr(base, "control_mode", CONTROL_MODE)
        if mode != CONTROL_MODE:
            raise NotImplementedError(f"ManiSkillAdapter.hold_action is {CONTROL_MODE}'s, the env runs {mode}")
        hold = np.zeros(self.act_dim, dtype=np.float32)
        if last is not None:
            hold[-1] = np.asarray(last, dtype=np.float32).reshape(-1)[-1]
            return hold
        gripper = base.agent.controller.controllers["gripper"]
        low, high = float(gripper.config.lower), float(gripper.config.upper)
        opening = float(_array(gripper.qpos).reshape(-1)[0])
        hold[-1] = np.clip(2.0 * (opening - low) / (high - low) - 1.0, -1.0, 1.0)
        return hold

    def close(self) -> None:
        self.env.close()


def make_adapter(
    task: str, obs_mode: str = "state", image_size: int | None = None, max_episode_steps: int | None = None
) -> ManiSkillAdapter:
    """:func:`make_env` behind the adapter interface."""
    env = make_env(task, obs_mode=obs_mode, max_episode_steps=max_episode_steps, image_size=image_size)
    return ManiSkillAdapter(env, task, uses_images=obs_mode == "rgb")
