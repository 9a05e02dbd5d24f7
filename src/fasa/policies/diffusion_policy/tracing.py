"""A traced, frozen copy of a denoiser for inference on a CPU.

TorchScript's freezing folds the weights into the graph and skips Python dispatch, which
dominates the small batch-1 forwards of a denoising loop. The trace computes the same
actions as the eager module; it is a copy, so it must be made again after the weights change.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from fasa.sampling import Denoiser


def freeze_module(module: nn.Module, example: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule | None:
    """``module`` traced on ``example`` and frozen, or None (with a warning) where TorchScript fails."""
    # torch marks TorchScript deprecated (its suggested torch.compile needs a C++ compiler
    # and a minute of compiling); the tracer's own warnings concern shapes fixed by design
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return torch.jit.freeze(torch.jit.trace(module.eval(), example, check_trace=False))
        except Exception as error:  # a torch without TorchScript: stay eager, say so
            warnings.warn(f"could not trace {type(module).__name__} ({error}); it runs eagerly", stacklevel=3)
            return None


def denoiser_example(
    sample_shape: tuple[int, int], cond_dim: int, timestep_dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs of a batch of one to trace a denoiser on: sample, (1,) timestep, condition."""
    return torch.zeros(1, *sample_shape), torch.zeros(1, dtype=timestep_dtype), torch.zeros(1, cond_dim)


def traced_denoiser(
    denoiser: nn.Module, sample_shape: tuple[int, int], cond_dim: int, timestep_dtype: torch.dtype
) -> Denoiser | None:
    """A frozen trace of ``denoiser(sample, timestep, condition)`` as a plain callable, or None.

    ``sample_shape``: (horizon, action dim) of one sample. The trace fixes a (B,) timestep;
    samplers hand out 0-d ones, which the callable expands.
    """
    frozen = freeze_module(denoiser, denoiser_example(sample_shape, cond_dim, timestep_dtype))
    if frozen is None:
        return None

    def call(sample: torch.Tensor, timestep: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        return frozen(sample, torch.as_tensor(timestep).reshape(-1).expand(sample.shape[0]), condition)

    return call
