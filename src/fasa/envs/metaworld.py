"""Meta-World (v3, MuJoCo) behind :class:`~fasa.envs.base.EnvAdapter`: the MT10 tasks with their scripted experts.

* **Seeding.** ``reset(seed)`` seeds the env's generator (``env.seed(seed)``) and draws the
  object and goal placement from it (Meta-World's ``seeded_rand_vec``), then resets MuJoCo's
  data (``mj_resetData``): an episode is a function of (task, seed), whatever the env ran
  before. The placements come from the same ranges as MT10's 50 fixed goals per task, but
  each seed draws its own, so held-out seeds are new placements. The goal is observed (MT10's
  setting, ``_partially_observable = False``), as the scripted experts need.
* **State.** ``[qpos (9), qvel (9), Meta-World's observation (39)]``: the arm's seven joints
  and the two gripper fingers from ``data.qpos``/``data.qvel``, then the benchmark's own vector
  (hand position, gripper opening, object poses, the previous step's copy of those, the goal).
  The joints lead, as in a ManiSkill3 state, so a policy with ``num_joints = 9`` reads them
  as FASA's proprio. ``onehot_tasks`` appends the task's one-hot among those tasks (a
  multi-task policy's condition).
* **Force.** F_t: per finger pad (left, then right), the sum over MuJoCo's active contacts
  touching the pad's geoms of :func:`mujoco.mj_contactForce`, rotated into the world frame and
  signed as the force *on* the pad, in newtons: 6 numbers, zero without contact.
* **Success** is the env's ``info["success"]``; an episode is done at ``max_episode_steps``
  (Meta-World's 500 by default).
"""

from __future__ import annotations

import numpy as np

from fasa.envs.base import EnvAdapter, Step
from fasa.envs.base import task_onehot as one_hot
from fasa.envs.contact import finger_forces
from fasa.envs.registry import METAWORLD_HORIZON, canonical_task, family_of
from fasa.errors import UsageError

ARM_JOINTS = ("right_j0", "right_j1", "right_j2", "right_j3", "right_j4", "right_j5", "right_j6", "r_close", "l_close")
"""The Sawyer's seven arm joints and its two gripper fingers: the 9 proprio joints of the state."""
PAD_BODIES = ("leftpad", "rightpad")
"""The finger-pad bodies whose geoms' contacts make F_t (left finger first, as ManiSkill3's)."""
RAW_OBS_DIM = 39
STATE_DIM = 2 * len(ARM_JOINTS) + RAW_OBS_DIM


def _env_class(task: str):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if task not in ALL_V3_ENVIRONMENTS:
        raise UsageError(f"{task!r} is not a Meta-World v3 environment")
    return ALL_V3_ENVIRONMENTS[task]


def expert_policy(task: str):
    """Meta-World's scripted expert of ``task`` (``metaworld.policies.ENV_POLICY_MAP``): ``get_action(raw_obs)``."""
    from metaworld.policies import ENV_POLICY_MAP

    task = canonical_task(task)
    if task not in ENV_POLICY_MAP:
        raise UsageError(f"Meta-World has no scripted expert for {task!r}")
    return ENV_POLICY_MAP[task]()


def task_onehot(task: str, tasks: tuple[str, ...]) -> np.ndarray:
    """The one-hot of ``task`` (metaworld/NAME or NAME) among ``tasks`` (float32): the shared rule on its canonical
    name."""
    return one_hot(canonical_task(task), tasks)


class MetaWorldAdapter(EnvAdapter):
    """One Meta-World v3 env of ``task`` (see the module docstring for what it returns)."""

    family = "metaworld"

    def __init__(
        self, task: str, max_episode_steps: int | None = None, onehot_tasks: tuple[str, ...] | None = None
    ) -> None:
        import mujoco

        self.task = canonical_task(task)
        if family_of(self.task).name != "metaworld":
            raise UsageError(f"{task!r} is not a Meta-World task")
        horizon = max_episode_steps or METAWORLD_HORIZON
        if not 1 <= horizon <= METAWORLD_HORIZON:
            raise UsageError(f"Meta-World episodes last at most {METAWORLD_HORIZON} steps, got {max_episode_steps}")
        self.max_episode_steps = horizon
        self.onehot = task_onehot(self.task, tuple(onehot_tasks)) if onehot_tasks else None
        env = _env_class(self.task)()
        # MT10's setting (the goal in the observation), placements drawn from the seeded generator
        env._partially_observable = False
        env.__dict__.pop("sawyer_observation_space", None)  # a cached_property: recomputed with the goal's bounds
        env.observation_space = env.sawyer_observation_space
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env._set_task_called = True
        self.env = env
        model = env.model
        self._qpos = np.array([model.jnt_qposadr[model.joint(name).id] for name in ARM_JOINTS])
        self._qvel = np.array([model.jnt_dofadr[model.joint(name).id] for name in ARM_JOINTS])
        self._pad_geoms = [
            {g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(body).id} for body in PAD_BODIES
        ]
        self._mujoco = mujoco
        self._raw: np.ndarray | None = None
        self._frame: np.ndarray | None = None
        self._steps = 0

    @property
    def obs_dim(self) -> int:
        return STATE_DIM + (len(self.onehot) if self.onehot is not None else 0)

    @property
    def act_dim(self) -> int:
        return int(np.prod(self.env.action_space.shape))

    @property
    def raw_observation(self) -> np.ndarray:
        """Meta-World's own 39-d observation of the current state (what its scripted experts read)."""
        if self._raw is None:
            raise RuntimeError("raw_observation before reset()")
        return self._raw

    def _state(self, raw: np.ndarray) -> np.ndarray:
        data = self.env.data
        parts = [data.qpos[self._qpos], data.qvel[self._qvel], raw]
        if self.onehot is not None:
            parts.append(self.onehot)
        return np.concatenate([np.asarray(p, dtype=np.float32).reshape(-1) for p in parts])

    def reset(self, seed: int) -> np.ndarray:
        self.env.seed(int(seed))
        raw, _ = self.env.reset()
        self._steps = 0
        self._raw = np.asarray(raw, dtype=np.float64)
        self._frame = self._state(self._raw)
        return self._frame

    def step(self, action: np.ndarray) -> Step:
        if self._raw is None:
            raise RuntimeError("step() before reset()")
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        raw, _, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        self._raw = np.asarray(raw, dtype=np.float64)
        self._frame = self._state(self._raw)
        done = bool(terminated or truncated) or self._steps >= self.max_episode_steps
        return Step(self._frame, bool(info["success"]), done)

    def observation(self) -> np.ndarray:
        if self._frame is None:
            raise RuntimeError("observation() before reset()")
        return self._frame

    def force(self) -> np.ndarray:
        mujoco, model, data = self._mujoco, self.env.model, self.env.data
        return finger_forces(mujoco, model, data, self._pad_geoms)

    def qpos_qvel(self) -> tuple[np.ndarray, np.ndarray]:
        data = self.env.data
        return np.array(data.qpos[self._qpos], dtype=np.float64), np.array(data.qvel[self._qvel], dtype=np.float64)

    def hold_action(self, last: np.ndarray | None = None) -> np.ndarray:
        """Meta-World's hold: a zero hand displacement (the mocap target stays where it is) and the gripper command
        the actuators hold now (``data.ctrl``: a step sets it to ``[a, -a]`` from the action's last entry, and a
        reset to ``[-1, 1]``, open), so ``last`` is not needed."""
        hold = np.zeros(self.act_dim, dtype=np.float32)
        hold[-1] = float(self.env.data.ctrl[0])
        return hold

    def close(self) -> None:
        self.env.close()


def make_adapter(
    task: str,
    obs_mode: str = "state",
    image_size: int | None = None,
    max_episode_steps: int | None = None,
    onehot_tasks: tuple[str, ...] | None = None,
) -> MetaWorldAdapter:
    if obs_mode != "state" or image_size is not None:
        raise UsageError(f"Meta-World tasks take state observations only, got {obs_mode=}, {image_size=}")
    return MetaWorldAdapter(task, max_episode_steps, onehot_tasks)


__all__ = ["ARM_JOINTS", "PAD_BODIES", "STATE_DIM", "MetaWorldAdapter", "expert_policy", "make_adapter", "task_onehot"]
