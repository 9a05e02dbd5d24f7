"""The feedback FASA reads, and the small pieces of math on it (pure numpy).

Data flows one way: an observation becomes a :class:`Feedback`, the controller turns
it into a decision. Nothing here keeps state across steps except :class:`ProprioNormalizer`'s
fixed statistics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_EPS = 1e-8


def _norm(v: np.ndarray) -> float:
    # math.sqrt of a dot product: np.linalg.norm costs several microseconds of dispatch per call.
    return math.sqrt(float(np.dot(v, v)))


def _as_vector(name: str, value) -> np.ndarray | None:
    if value is None:
        return None
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError(f"Feedback.{name} must not be empty")
    return array


@dataclass(frozen=True)
class Feedback:
    """What FASA sees of one control step.

    ``vision`` is the policy's own visual feature (any shape, flattened), ``force`` the
    gripper contact force (any shape, flattened; None where the robot has no force sensing).
    ``qpos`` and ``qvel`` are joint positions and velocities, already normalized per joint
    (see :class:`ProprioNormalizer`).
    """

    qpos: np.ndarray
    qvel: np.ndarray
    vision: np.ndarray | None = None
    force: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("qpos", "qvel", "vision", "force"):
            object.__setattr__(self, name, _as_vector(name, getattr(self, name)))
        if self.qpos is None or self.qvel is None:
            raise ValueError("Feedback.qpos and Feedback.qvel are required")

    def first_non_finite(self) -> str | None:
        """Name of the first field holding a NaN or inf, or None when all are finite."""
        for name in ("vision", "force", "qpos", "qvel"):
            value = getattr(self, name)
            if value is not None and not np.isfinite(value).all():
                return name
        return None


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """a.b / (max(|a|, eps) max(|b|, eps)): a zero vector gives 0, as torch's cosine_similarity."""
    return float(np.dot(a, b)) / (max(_norm(a), _EPS) * max(_norm(b), _EPS))


def contact_cosine(force: np.ndarray, previous: np.ndarray, threshold: float | None) -> float:
    """The force cosine, contact-aware when ``threshold`` (newtons) is set.

    Below the threshold a force means 'no contact': no contact twice is no change (1),
    contact made or broken is the largest change (-1); two contacts compare by plain cosine.
    """
    if threshold is None:
        return cosine(force, previous)
    touching_now = _norm(force) >= threshold
    touching_before = _norm(previous) >= threshold
    if not touching_now and not touching_before:
        return 1.0
    if touching_now != touching_before:
        return -1.0
    return cosine(force, previous)


def motion_index(qpos: np.ndarray, qvel: np.ndarray, previous_qpos: np.ndarray | None) -> float:
    """MotionIndex = |qdot_t| + |q_t - q_t-1| (Euclidean norms; the second term is 0 on the first step)."""
    index = _norm(qvel)
    if previous_qpos is not None:
        index += _norm(qpos - previous_qpos)
    return index


@dataclass(frozen=True)
class ProprioNormalizer:
    """Standardizes joint positions and velocities with a dataset's per-joint statistics."""

    qpos_mean: np.ndarray
    qpos_std: np.ndarray
    qvel_mean: np.ndarray
    qvel_std: np.ndarray
    min_std: float = 1e-2
    """Joints that barely move in the data (std below this) are scaled by this, not by ~0."""

    def __post_init__(self) -> None:
        for name in ("qpos_mean", "qpos_std", "qvel_mean", "qvel_std"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        if self.qpos_mean.shape != self.qpos_std.shape or self.qvel_mean.shape != self.qvel_std.shape:
            raise ValueError("ProprioNormalizer: each mean must have the shape of its std")
        if np.any(self.qpos_std < 0) or np.any(self.qvel_std < 0):
            raise ValueError("ProprioNormalizer: standard deviations must be >= 0")

    @classmethod
    def fit(cls, qpos: np.ndarray, qvel: np.ndarray, min_std: float = 1e-2) -> ProprioNormalizer:
        """Statistics of (N, joints) arrays of positions and velocities."""
        qpos, qvel = np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64)
        if qpos.ndim != 2 or qvel.ndim != 2 or len(qpos) < 2 or len(qvel) < 2:
            raise ValueError(f"ProprioNormalizer.fit needs (N>=2, joints) arrays, got {qpos.shape=}, {qvel.shape=}")
        return cls(qpos.mean(0), qpos.std(0), qvel.mean(0), qvel.std(0), min_std)

    def normalize(self, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.asarray(qpos, dtype=np.float64).reshape(-1)
        qvel = np.asarray(qvel, dtype=np.float64).reshape(-1)
        if qpos.shape != self.qpos_mean.shape or qvel.shape != self.qvel_mean.shape:
            raise ValueError(
                f"ProprioNormalizer expects {self.qpos_mean.size} joint positions and {self.qvel_mean.size} "
                f"velocities, got {qpos.size} and {qvel.size}"
            )
        return (
            (qpos - self.qpos_mean) / np.maximum(self.qpos_std, self.min_std),
            (qvel - self.qvel_mean) / np.maximum(self.qvel_std, self.min_std),
        )

    def to_dict(self) -> dict:
        return {
            "qpos_mean": self.qpos_mean.tolist(),
            "qpos_std": self.qpos_std.tolist(),
            "qvel_mean": self.qvel_mean.tolist(),
            "qvel_std": self.qvel_std.tolist(),
            "min_std": self.min_std,
        }

    @classmethod
    def from_dict(cls, data: dict) -> ProprioNormalizer:
        return cls(**data)
