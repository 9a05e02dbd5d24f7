"""Which simulator family a task belongs to, and the adapter that runs it.

Task names (what ``--task`` and ``--tasks`` take):

* **ManiSkill3**: its env ids, CamelCase with ``-v1`` (``PickCube-v1``, ``PushCube-v1``,
  ``StackCube-v1``);
* **Meta-World**: its v3 env names, lower-case with ``-v3`` (``pick-place-v3``, ``reach-v3``,
  ...), the ten of MT10. ``metaworld/pick-place-v3`` is accepted too and means the same task;
  the bare name is canonical (run folders and demonstration folders are named by it).

A suite name (``MT10``) stands for its tasks where a command takes several (``fasa data``).
Importing this module loads no simulator; :func:`make_adapter` imports the family's module.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from fasa.errors import UsageError

MT10 = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
"""Meta-World's MT10, in its benchmark order (the order of a task one-hot)."""

SUITES = {"MT10": MT10}

METAWORLD_PREFIX = "metaworld/"
METAWORLD_HORIZON = 500
"""Meta-World's own episode length (``max_path_length``) for every v3 task."""


@dataclass(frozen=True)
class Family:
    name: str
    module: str
    """The adapter module: it has ``make_adapter(task, obs_mode, image_size, max_episode_steps)``."""
    horizons: dict[str, int]
    """Task name -> evaluation horizon (env steps)."""
    observations: tuple[str, ...]
    """The obs modes it supports."""


def _maniskill_horizons() -> dict[str, int]:
    from fasa.envs.maniskill import TASKS  # numpy only: the simulator loads in make_env

    return {name: spec.max_episode_steps for name, spec in TASKS.items()}


FAMILIES = {
    "maniskill": Family("maniskill", "fasa.envs.maniskill", _maniskill_horizons(), ("state", "rgb")),
    "metaworld": Family("metaworld", "fasa.envs.metaworld", dict.fromkeys(MT10, METAWORLD_HORIZON), ("state",)),
}


def canonical_task(task: str) -> str:
    """The name a task is stored under: ``metaworld/X`` is ``X``."""
    return task[len(METAWORLD_PREFIX) :] if task.startswith(METAWORLD_PREFIX) else task


def family_of(task: str) -> Family:
    """The family of ``task``; a UsageError naming the supported tasks for an unknown one."""
    name = canonical_task(task)
    for family in FAMILIES.values():
        if name in family.horizons:
            return family
    raise UsageError(f"unknown task {task!r}; supported: {sorted(all_tasks())} (suites: {sorted(SUITES)})")


def task_family(task: str) -> str:
    """``maniskill`` or ``metaworld``."""
    return family_of(task).name


def check_task(task: str) -> str:
    """The canonical name of a known task (a UsageError otherwise)."""
    family_of(task)
    return canonical_task(task)


def horizon(task: str) -> int:
    """The evaluation horizon of ``task`` (env steps)."""
    return family_of(task).horizons[canonical_task(task)]


def all_tasks() -> list[str]:
    return [name for family in FAMILIES.values() for name in family.horizons]


def expand_tasks(names) -> list[str]:
    """Task names with suites replaced by their tasks, canonical, checked, without repeats."""
    tasks: list[str] = []
    for name in names:
        for task in SUITES.get(name, (name,)):
            task = check_task(task)
            if task not in tasks:
                tasks.append(task)
    return tasks


def suite_of(task: str) -> str | None:
    """The suite holding ``task`` (MT10 for its ten), or None."""
    name = canonical_task(task)
    return next((suite for suite, tasks in SUITES.items() if name in tasks), None)


def make_adapter(task: str, obs_mode: str = "state", image_size: int | None = None, max_episode_steps=None, **options):
    """An :class:`~fasa.envs.base.EnvAdapter` of ``task``, its family's simulator loaded."""
    family = family_of(task)
    if obs_mode not in family.observations:
        raise UsageError(f"{family.name} tasks support obs modes {family.observations}, got {obs_mode!r}")
    module = importlib.import_module(family.module)
    return module.make_adapter(
        canonical_task(task), obs_mode=obs_mode, image_size=image_size, max_episode_steps=max_episode_steps, **options
    )


__all__ = [
    "FAMILIES",
    "MT10",
    "SUITES",
    "Family",
    "all_tasks",
    "canonical_task",
    "check_task",
    "expand_tasks",
    "family_of",
    "horizon",
    "make_adapter",
    "suite_of",
    "task_family",
]
