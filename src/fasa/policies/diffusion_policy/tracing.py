"""A traced, frozen copy of a denoiser for inference on a CPU (the ``traced`` engine).

TorchScript's freezing folds the weights into the graph and skips Python dispatch, which
dominates the small batch-1 forwards of a denoising loop. The trace computes the same
actions as the eager module; it is a copy, so it must be made again after the weights change.
The engines themselves (this one, ONNX Runtime, OpenVINO) live in :mod:`fasa.sampling.engines`;
these are the names the policy modules have always imported.
"""

from __future__ import annotations

import torch
from torch import nn

from fasa.sampling import Denoiser
from fasa.sampling.engines import DenoiserSignature, TracedEngine, freeze_module


def denoiser_example(
    sample_shape: tuple[int, int], cond_dim: int, timestep_dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs of a batch of one to trace a denoiser on: sample, (1,) timestep, condition."""
    return DenoiserSignature(tuple(sample_shape), cond_dim, timestep_dtype).example(batch=1)


def traced_denoiser(
    denoiser: nn.Module, sample_shape: tuple[int, int], cond_dim: int, timestep_dtype: torch.dtype
) -> Denoiser | None:
    """A frozen trace of ``denoiser(sample, timestep, condition)`` as a plain callable, or None.

    ``sample_shape``: (horizon, action dim) of one sample. The trace fixes a (B,) timestep;
    samplers hand out 0-d ones, which the callable expands.
    """
    signature = DenoiserSignature(tuple(sample_shape), cond_dim, timestep_dtype)
    frozen = freeze_module(denoiser, signature.example(batch=1))
    return None if frozen is None else TracedEngine(frozen, signature)


__all__ = ["denoiser_example", "freeze_module", "traced_denoiser"]
