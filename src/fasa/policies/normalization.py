"""A policy's per-dim standardization, stored as torch buffers in its checkpoint: the one place a policy's inputs
are normalized.

Training (the policy's observation, its auxiliary targets, the demonstrations' MotionIndex
statistics) and inference (the denoiser's condition, FASA's ``qpos``/``qvel``) all go through
:class:`Normalizer`, so the units a denoiser was trained in are the units it is fed.
Arithmetic stays in float32, as the policy computes, in torch and in numpy alike. The formula, the statistics and
their floor are the core's (:mod:`fasa.standardize`), which FASA's own ``ProprioNormalizer`` uses too; ``MIN_STD``
and ``standardize`` are importable from here as before.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fasa.standardize import MIN_STD, floored_std, moments, standardize, unstandardize


class Normalizer(nn.Module):
    """Standardizes the last dim with fixed per-dim ``mean`` and ``std`` (stored as buffers).

    ``std`` is clamped to :data:`MIN_STD` when the normalizer is made from statistics, so a
    constant dim of the data (a goal that never moves) does not blow up.
    """

    def __init__(self, mean: np.ndarray | torch.Tensor, std: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32)
        std = torch.as_tensor(std, dtype=torch.float32)
        if mean.ndim != 1 or mean.shape != std.shape:
            raise ValueError(
                f"Normalizer needs 1-d mean and std of one shape, got {tuple(mean.shape)=}, {tuple(std.shape)=}"
            )
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", floored_std(std).clone())

    @classmethod
    def identity(cls, dims: int) -> Normalizer:
        """Zero mean and unit std: a placeholder until statistics (or a checkpoint's buffers) arrive."""
        return cls(torch.zeros(dims), torch.ones(dims))

    @classmethod
    def fit(cls, data: np.ndarray) -> Normalizer:
        """The statistics of ``data`` (N, dims), computed in its own dtype (float32 demonstrations)."""
        data = np.asarray(data)
        if data.ndim != 2 or len(data) < 1:
            raise ValueError(f"Normalizer.fit needs an (N>=1, dims) array, got {data.shape=}")
        return cls(*moments(data))

    @classmethod
    def fit_range(cls, data: np.ndarray) -> Normalizer:
        """The affine map of each dim's [min, max] in ``data`` (N, dims) onto [-1, 1] (LeRobot's
        ``MIN_MAX``): centre ``(max + min) / 2``, scale ``(max - min) / 2``."""
        data = np.asarray(data)
        if data.ndim != 2 or len(data) < 1:
            raise ValueError(f"Normalizer.fit_range needs an (N>=1, dims) array, got {data.shape=}")
        low, high = data.min(0), data.max(0)
        return cls((high + low) / 2, (high - low) / 2)

    @classmethod
    def fit_by(cls, data: np.ndarray, method: str) -> Normalizer:
        """:meth:`fit` for ``zscore``, :meth:`fit_range` for ``minmax``."""
        if method == "zscore":
            return cls.fit(data)
        if method == "minmax":
            return cls.fit_range(data)
        raise ValueError(f"normalization must be 'zscore' or 'minmax', got {method!r}")

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`forward`: ``x * std + mean``."""
        return unstandardize(x, self.mean, self.std)

    @property
    def dims(self) -> int:
        return self.mean.shape[0]

    def forward(self, x: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """``x`` (..., dims) in normalized units; with ``index``, ``x`` holds only those dims."""
        if index is None:
            return standardize(x, self.mean, self.std)
        return standardize(x, self.mean[index], self.std[index])

    def normalize_array(self, x: np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """:meth:`forward` on a numpy array, as float32."""
        mean, std = self.mean.numpy(), self.std.numpy()
        if index is not None:
            mean, std = mean[index], std[index]
        return standardize(x, mean, std).astype(np.float32)


__all__ = ["MIN_STD", "Normalizer", "standardize"]
