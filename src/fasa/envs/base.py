"""The one interface the rollout, data and evaluation code use for every simulator family.

An :class:`EnvAdapter` is one single-env simulator of one task. It hands out what FASA and the
policy read, in the project's conventions, so that the code above it never touches a
simulator's own API:

* ``reset(seed)`` starts an episode that is a function of (task, seed) alone, whatever the
  env ran before, and returns the first frame;
* ``step(action)`` returns a :class:`Step` (the next frame, whether the task is solved now,
  whether the episode is over);
* a frame is what the policy keeps of one step: the state vector (float32, ``obs_dim``), or
  for an RGB observation ``(state, image)`` with a uint8 (H, W, 3) camera image. The state's
  first ``2 * num_joints`` entries are the arm's joint positions then velocities, which the
  policy normalizes with its dataset's statistics for FASA's MotionIndex;
* ``hold_action(last)`` is the action that keeps the robot still for a step (while it waits for a chunk);
* ``force()`` is F_t, the contact force on the two fingers (left then right, world frame,
  newtons, 6 numbers), or None where a family has no such signal.

Adding a simulator family means writing one adapter module with a ``make_adapter(task, ...)``
function and naming it in :mod:`fasa.envs.registry`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np

Frame = np.ndarray | tuple[np.ndarray, np.ndarray]
"""One step's observation as the policy keeps it: a state vector, or (state, uint8 image)."""


def task_onehot(task: str, tasks: tuple[str, ...]) -> np.ndarray:
    """The one-hot of ``task`` among ``tasks`` (float32): a multi-task policy's condition, which ends its state."""
    from fasa.errors import UsageError

    if task not in tasks:
        raise UsageError(f"{task!r} is not one of the policy's tasks {list(tasks)}")
    onehot = np.zeros(len(tasks), dtype=np.float32)
    onehot[list(tasks).index(task)] = 1.0
    return onehot


class Step(NamedTuple):
    frame: Frame
    success: bool
    """The task is solved in the state this step reached (the simulator's own success flag)."""
    done: bool
    """The episode is over (terminated or at its horizon); another step needs a reset first."""


class EnvAdapter(ABC):
    """A single env of one task behind the project's conventions (see the module docstring)."""

    family: str = ""
    """The simulator family's name in :data:`fasa.envs.registry.FAMILIES`."""
    task: str
    """The task's canonical name (as :func:`fasa.envs.registry.canonical_task` gives it)."""
    max_episode_steps: int
    """The horizon: ``step`` reports ``done`` at this many steps after a reset."""
    uses_images: bool = False
    """Frames are (state, image) rather than a state vector."""

    @property
    @abstractmethod
    def obs_dim(self) -> int:
        """Length of the state vector."""

    @property
    @abstractmethod
    def act_dim(self) -> int:
        """Length of an action."""

    @abstractmethod
    def reset(self, seed: int) -> Frame:
        """Start the episode of env seed ``seed`` (as if the env were new); returns its first frame."""

    @abstractmethod
    def step(self, action: np.ndarray) -> Step:
        """Apply one action."""

    @abstractmethod
    def observation(self) -> Frame:
        """The frame of the current state (what the last ``reset`` or ``step`` returned)."""

    @abstractmethod
    def force(self) -> np.ndarray | None:
        """F_t: contact forces on the left and the right finger, world frame, newtons, shape (6,); None if unsensed."""

    @abstractmethod
    def qpos_qvel(self) -> tuple[np.ndarray, np.ndarray]:
        """The arm's (and gripper's) joint positions and velocities from the simulator state, raw units."""

    def hold_action(self, last: np.ndarray | None = None) -> np.ndarray:
        """The action that keeps the robot where it is for one step: what it runs while it waits for a chunk
        (``fasa eval --delay``: every request under ``--execution sync``, an episode's first request under any).

        ``last``: the action executed last (None at an episode's start), for an action space where holding depends
        on it (an absolute gripper command). An adapter whose action space has no such action says so here.
        """
        raise NotImplementedError(f"{type(self).__name__} defines no hold action (EnvAdapter.hold_action)")

    def close(self) -> None:  # noqa: B027  (an adapter without resources has nothing to close)
        """Free the simulator."""

    def __enter__(self) -> EnvAdapter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["EnvAdapter", "Frame", "Step"]
