"""A synthetic pick-and-place feedback trace, to see what the controller does without a simulator.

Four phases, like a grasp: free reaching (fast joints, no contact, a slowly drifting
scene), closing on the object (slowing, contact made), lifting (contact held, the scene
moves with the gripper), holding still at the goal. Deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasa.config import FASAConfig
from fasa.controller import Decision, replay
from fasa.feedback import Feedback

PHASES = (("reach", 5), ("grasp", 3), ("lift", 4), ("hold", 3))


def synthetic_trace(seed: int = 0, joints: int = 9, feature_dim: int = 16) -> tuple[list[Feedback], list[str]]:
    rng = np.random.default_rng(seed)
    qpos = rng.normal(size=joints)
    feature = rng.normal(size=feature_dim)
    trace, labels = [], []
    speeds = {"reach": 1.2, "grasp": 0.3, "lift": 0.8, "hold": 0.05}
    for phase, length in PHASES:
        for _ in range(length):
            qvel = speeds[phase] * rng.normal(size=joints) / np.sqrt(joints)
            qpos = qpos + 0.5 * qvel
            drift = {"reach": 0.2, "grasp": 1.0, "lift": 0.6, "hold": 0.02}[phase]
            feature = feature + drift * rng.normal(size=feature_dim)
            force = (
                np.zeros(6)
                if phase == "reach"
                else np.abs(rng.normal(5.0, 1.0, size=6)) * np.array([1, 1, 1, -1, -1, -1])
            )
            trace.append(Feedback(qpos=qpos.copy(), qvel=qvel, vision=feature.copy(), force=force))
            labels.append(phase)
    return trace, labels


@dataclass(frozen=True)
class ScheduleRow:
    request: int
    phase: str
    decisions: dict[str, Decision]


def schedules(configs: dict[str, FASAConfig], seed: int = 0) -> list[ScheduleRow]:
    """Each named configuration's decisions over the synthetic trace, request by request."""
    trace, labels = synthetic_trace(seed)
    per_mode = {name: replay(config, trace) for name, config in configs.items()}
    return [ScheduleRow(i, labels[i], {name: per_mode[name][i] for name in configs}) for i in range(len(trace))]
