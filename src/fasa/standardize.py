"""Per-dim standardization with a dataset's statistics, written once: ``(x - mean) / max(std, MIN_STD)``.

Two classes standardize with it, each in its own dtype: FASA's :class:`fasa.feedback.ProprioNormalizer` (a robot's
joint statistics, numpy float64, the floor applied as it normalizes) and a policy's
:class:`fasa.policies.normalization.Normalizer` (torch buffers in the checkpoint, float32, the floor applied when it
is made). The statistics, their floor and the formula are this module's, so both mean the same thing by them.
Pure numpy; torch tensors go through the same functions.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np

Values = TypeVar("Values")
"""A numpy array or a torch tensor: the formulas are plain arithmetic on either."""

MIN_STD = 1e-2
"""Dims that barely vary in the data are divided by this, not by ~0."""


def standardize(x: Values, mean: Values, std: Values) -> Values:
    """``(x - mean) / std`` for tensors or arrays: the formula is written here only."""
    return (x - mean) / std


def unstandardize(x: Values, mean: Values, std: Values) -> Values:
    """The inverse of :func:`standardize`: ``x * std + mean``."""
    return x * std + mean


def floored_std(std: Values, min_std: float = MIN_STD) -> Values:
    """``std`` with every entry below ``min_std`` raised to it (a torch tensor through its ``clamp_min``)."""
    clamp = getattr(std, "clamp_min", None)
    return clamp(min_std) if callable(clamp) else np.maximum(std, min_std)


def moments(data: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per-dim mean and (population) std of ``data`` (N, dims), in its own dtype."""
    return data.mean(0), data.std(0)


__all__ = ["MIN_STD", "floored_std", "moments", "standardize", "unstandardize"]
