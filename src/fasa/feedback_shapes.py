"""The shapes of one episode's feedback, which :class:`~fasa.runtime.FASARuntime` checks at every request.

:class:`~fasa.feedback.Feedback` flattens whatever it is given (its math reads any shape as one vector), so a
``(1, 7)`` qpos, a batch of robots ``(B, 7)``, a qvel of 3 joints beside a qpos of 7 or a 2-number force would all
run, silently deciding from the wrong signals. The runtime knows episodes, so it checks here: the first request
after a reset must pass the rules below and fixes the shapes; every later request of the episode must repeat them.

- ``qpos``: 1-D, one number per joint (one robot per runtime);
- ``qvel``: qpos's shape (the same joints' velocities);
- ``force``: 1-D, 3 numbers (newtons, x y z) per sensed contact: ``(3,)`` for one finger, ``(6,)`` for the shipped
  envs' two (:meth:`fasa.envs.base.EnvAdapter.force`); None (no sensor) is not checked;
- ``vision``: the policy's own feature, any shape (it is flattened), but the same at every request.
"""

from __future__ import annotations

from typing import Any

import numpy as np

FORCE_WIDTH = 3
"""Numbers per sensed contact force: x, y, z."""

FIELDS = ("qpos", "qvel", "vision", "force")


def _shape(value: Any) -> tuple[int, ...] | None:
    # np.shape reads .shape where there is one (numpy, torch), so no array is copied for it.
    return None if value is None else tuple(int(n) for n in np.shape(value))


def _first_request_problem(name: str, shape: tuple[int, ...], qpos: tuple[int, ...] | None) -> str | None:
    """What is wrong with a field's shape on its own (None: nothing), for the request that fixes it."""
    if name == "qpos" and len(shape) != 1:
        return f"must be 1-D, (joints,), got shape {shape} (one robot per runtime)"
    if name == "qvel" and qpos is not None and shape != qpos:
        return f"must have qpos's shape {qpos}, got {shape}"
    if name == "force" and (len(shape) != 1 or shape[0] < FORCE_WIDTH or shape[0] % FORCE_WIDTH):
        return (
            f"must be 1-D, {FORCE_WIDTH} numbers (newtons) per sensed contact, e.g. (3,) for one finger or (6,) "
            f"for two, got shape {shape}"
        )
    return None


class FeedbackShapes:
    """One episode's feedback shapes: the first request fixes them, later ones must repeat them."""

    def __init__(self) -> None:
        self.fixed: dict[str, tuple[int, ...]] = {}
        """Each field's shape since the episode's first request that held it (a force may first come later)."""

    def reset(self) -> None:
        """A new episode: its first request fixes the shapes again."""
        self.fixed.clear()

    def check(self, request: str, qpos: Any, qvel: Any, vision: Any = None, force: Any = None) -> None:
        """Raise a one-line ValueError naming ``request`` (e.g. "request 3 since reset"), the field, and the expected
        and the got shape, where this request's feedback breaks the rules or differs from the episode's shapes.

        A missing qpos or qvel is left to :class:`~fasa.feedback.Feedback`, which names it.
        """
        shapes = {"qpos": _shape(qpos), "qvel": _shape(qvel), "vision": _shape(vision), "force": _shape(force)}
        for name in FIELDS:
            shape = shapes[name]
            if shape is None:
                continue
            fixed = self.fixed.get(name)
            if fixed is None:
                problem = _first_request_problem(name, shape, shapes["qpos"])
                if problem is not None:
                    raise ValueError(f"{request}: Feedback.{name} {problem}")
            elif shape != fixed:
                raise ValueError(
                    f"{request}: Feedback.{name} has shape {shape}, the episode's first request had {fixed} "
                    "(call reset() between episodes)"
                )
        for name in FIELDS:
            if shapes[name] is not None:
                self.fixed.setdefault(name, shapes[name])


__all__ = ["FORCE_WIDTH", "FeedbackShapes"]
