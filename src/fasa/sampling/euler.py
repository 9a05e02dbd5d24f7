"""Euler integration of a flow-matching velocity field: its times for N steps, and one step per lane.

Convention (as in pi0 / openpi): ``x_t = t * noise + (1 - t) * actions``, the model predicts
``v = noise - actions``, and sampling integrates from t = 1 (noise) to t = 0 (actions) in N
equal steps of ``dt = -1 / N``: ``x <- x + dt * v(x, t)``. diffusers'
``FlowMatchEulerDiscreteScheduler`` takes the same step (``x + (sigma_next - sigma) * v``) on the
same times given as its sigmas, up to the rounding of ``sigma_next - sigma``.

:class:`fasa.sampling.FlowMatchingSampler` loops over :func:`step` with one step count; the
server's continuous batcher calls it with one step count per lane, each lane's ``dt`` rounded to
the sample's dtype as torch rounds the Python float of a lone call, so a lane gets bit for bit
what the sampler gives it alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from fasa.sampling.schedule import check_steps


def step_size(num_steps: int) -> float:
    """``dt`` of an ``num_steps``-step run (negative: time runs from 1 down to 0)."""
    return -1.0 / num_steps


def timesteps(num_steps: int) -> list[float]:
    """The flow times of the ``num_steps`` velocity calls, ``1 + i * dt``: 1, 1 - 1/N, ..., 1/N.

    Computed in double precision; the denoiser's timestep tensor rounds them to its dtype.
    """
    check_steps(num_steps)
    dt = step_size(num_steps)
    return [1.0 + i * dt for i in range(num_steps)]


def step(sample: torch.Tensor, velocity: torch.Tensor, num_steps: int | Sequence[int]) -> torch.Tensor:
    """One Euler step of an ``num_steps``-step run: ``sample + dt * velocity``.

    ``num_steps`` is an int for a batch that shares it, or one per sample (the first dimension
    of ``sample``) for lanes at their own step counts.
    """
    if isinstance(num_steps, int):
        return sample + step_size(num_steps) * velocity
    lanes = (sample.shape[0],) + (1,) * (sample.ndim - 1)
    dt = torch.tensor([step_size(n) for n in num_steps], dtype=sample.dtype, device=sample.device)
    return sample + dt.reshape(lanes) * velocity


__all__ = ["step", "step_size", "timesteps"]
