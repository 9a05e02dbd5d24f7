"""The force on each finger of a MuJoCo gripper, summed over its contacts (Meta-World's and LIBERO's force channel)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def finger_forces(mujoco: Any, model: Any, data: Any, fingers: Sequence[Any]) -> np.ndarray:
    """(3 * len(fingers),): the world-frame contact force on each finger, whose geoms are ``fingers[k]`` (a set of
    geom ids), from MuJoCo's constraint forces (``mujoco`` is the module: each simulator brings its own version)."""
    forces = np.zeros((len(fingers), 3))
    wrench = np.zeros(6)
    for i in range(data.ncon):
        contact = data.contact[i]
        if contact.efc_address < 0:  # excluded or inactive: no constraint force
            continue
        for finger, geoms in enumerate(fingers):
            on_first, on_second = contact.geom1 in geoms, contact.geom2 in geoms
            if on_first == on_second:  # not this finger, or the finger against itself
                continue
            mujoco.mj_contactForce(model, data, i, wrench)
            # the contact frame's rows are its axes (normal first, from geom1 to geom2); the force acts on geom2
            # along +normal and on geom1 opposite
            world = contact.frame.reshape(3, 3).T @ wrench[:3]
            forces[finger] += world if on_second else -world
    return forces.reshape(-1)


__all__ = ["finger_forces"]
