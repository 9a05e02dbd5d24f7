"""The feedback FASA reads, and the small pieces of math on it (pure numpy).

Data flows one way: an observation becomes a :class:`Feedback`, the controller turns
it into a decision. Nothing here keeps state across steps except :class:`ProprioNormalizer`'s
fixed statistics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fasa.standardize import MIN_STD, floored_std, moments, standardize

_EPS = 1e-8
_SQUARES = (2.0**-900, 2.0**900)
"""A vector whose sum of squares lies in this range needs no rescaling: its dot products neither overflow nor lose
their leading digits to underflow."""


def _pow2(x: float, exp: int) -> float:
    """x * 2**exp, saturating to +-inf where math.ldexp would raise OverflowError (it underflows quietly)."""
    try:
        return math.ldexp(x, exp)
    except OverflowError:
        return math.copysign(math.inf, x)


def _rescaled(v: np.ndarray) -> tuple[np.ndarray, int, float]:
    """(u, e, |u|) with v = u * 2**e, so that u's squares neither overflow nor underflow.

    Most vectors come back as they are (e = 0). Others are divided by a power of two near their
    largest entry, which is exact (save for entries far below the largest), so dot products and
    norms of u equal those of v times powers of two, bit for bit. A zero vector stays (0, 0, 0).
    """
    square = float(np.dot(v, v))
    # math.sqrt of a dot product: np.linalg.norm costs several microseconds of dispatch per call.
    if _SQUARES[0] <= square <= _SQUARES[1]:
        return v, 0, math.sqrt(square)
    if square == 0.0 and not v.any():  # a zero vector (a tiny nonzero one can square to 0 too)
        return v, 0, 0.0
    exp = math.frexp(float(np.max(np.abs(v))))[1]
    unit = np.ldexp(v, -exp)
    return unit, exp, math.sqrt(float(np.dot(unit, unit)))


def _norm(v: np.ndarray) -> float:
    """|v| (Euclidean) of a finite vector; inf only where |v| itself exceeds the float range."""
    _, exp, unit_norm = _rescaled(v)
    return _pow2(unit_norm, exp)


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
    """a.b / (max(|a|, eps) max(|b|, eps)): a zero vector gives 0, as torch's cosine_similarity.

    Finite for any finite a and b (no overflow however large, no NaN however small), and in [-1, 1].
    """
    unit_a, exp_a, norm_a = _rescaled(a)
    unit_b, exp_b, norm_b = _rescaled(b)
    # With a = u_a 2**e_a: a.b = 2**(e_a + e_b) u_a.u_b and max(|a|, eps) = 2**e_a max(|u_a|, eps 2**-e_a), so the
    # powers of two cancel. eps 2**-e saturates to inf only for a subnormal |a| (below ~4e-317); the true cosine, at
    # most |a| / eps, is then a subnormal too, and the 0 this gives differs from it by less than 1e-308.
    denominator = max(norm_a, _pow2(_EPS, -exp_a)) * max(norm_b, _pow2(_EPS, -exp_b))
    # Cauchy-Schwarz bounds the ratio by 1; the clamp only removes rounding beyond it.
    return min(1.0, max(-1.0, float(np.dot(unit_a, unit_b)) / denominator))


def contact_cosine(force: np.ndarray, previous: np.ndarray, threshold: float | None) -> float:
    """The force cosine, contact-aware when ``threshold`` (newtons) is set.

    Below the threshold a force means 'no contact': no contact twice is no change (1),
    contact made or broken is the largest change (-1); two contacts compare by plain cosine.
    """
    if threshold is None:
        return cosine(force, previous)
    # _norm neither overflows nor underflows, so the comparison holds for any finite force.
    touching_now = _norm(force) >= threshold
    touching_before = _norm(previous) >= threshold
    if not touching_now and not touching_before:
        return 1.0
    if touching_now != touching_before:
        return -1.0
    return cosine(force, previous)


def motion_index(qpos: np.ndarray, qvel: np.ndarray, previous_qpos: np.ndarray | None) -> float:
    """MotionIndex = |qdot_t| + |q_t - q_t-1| (Euclidean norms; the second term is 0 on the first step).

    Finite wherever the true value fits a float; inf (which the controller treats as invalid) only beyond.
    """
    index = _norm(qvel)
    if previous_qpos is not None:
        # |q_t - q_t-1| = 2 |q_t/2 - q_t-1/2|: the halves' difference cannot overflow, and halving is exact
        # (save for subnormal entries), so ordinary inputs give the plain difference's norm bit for bit.
        index += 2.0 * _norm(qpos / 2 - previous_qpos / 2)
    return index


@dataclass(frozen=True)
class ProprioNormalizer:
    """Standardizes joint positions and velocities with a dataset's per-joint statistics (:mod:`fasa.standardize`'s
    formula and floor, in float64)."""

    qpos_mean: np.ndarray
    qpos_std: np.ndarray
    qvel_mean: np.ndarray
    qvel_std: np.ndarray
    min_std: float = MIN_STD
    """Joints that barely move in the data (std below this) are scaled by this, not by ~0."""

    def __post_init__(self) -> None:
        for name in ("qpos_mean", "qpos_std", "qvel_mean", "qvel_std"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        if self.qpos_mean.shape != self.qpos_std.shape or self.qvel_mean.shape != self.qvel_std.shape:
            raise ValueError("ProprioNormalizer: each mean must have the shape of its std")
        if np.any(self.qpos_std < 0) or np.any(self.qvel_std < 0):
            raise ValueError("ProprioNormalizer: standard deviations must be >= 0")

    @classmethod
    def fit(cls, qpos: np.ndarray, qvel: np.ndarray, min_std: float = MIN_STD) -> ProprioNormalizer:
        """Statistics of (N, joints) arrays of positions and velocities."""
        qpos, qvel = np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64)
        if qpos.ndim != 2 or qvel.ndim != 2 or len(qpos) < 2 or len(qvel) < 2:
            raise ValueError(f"ProprioNormalizer.fit needs (N>=2, joints) arrays, got {qpos.shape=}, {qvel.shape=}")
        return cls(*moments(qpos), *moments(qvel), min_std)

    def normalize(self, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.asarray(qpos, dtype=np.float64).reshape(-1)
        qvel = np.asarray(qvel, dtype=np.float64).reshape(-1)
        if qpos.shape != self.qpos_mean.shape or qvel.shape != self.qvel_mean.shape:
            raise ValueError(
                f"ProprioNormalizer expects {self.qpos_mean.size} joint positions and {self.qvel_mean.size} "
                f"velocities, got {qpos.size} and {qvel.size}"
            )
        return (
            standardize(qpos, self.qpos_mean, floored_std(self.qpos_std, self.min_std)),
            standardize(qvel, self.qvel_mean, floored_std(self.qvel_std, self.min_std)),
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
