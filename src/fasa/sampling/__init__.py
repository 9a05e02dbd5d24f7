"""Sampling: the samplers whose step count is chosen per call, and the engines that run the denoiser.

* :mod:`fasa.sampling.ddim` and :mod:`fasa.sampling.euler`: one file per sampler whose math is
  fasa's, each with its timesteps for N steps and a step for samples at their own timesteps (a
  request alone, or the lanes of `fasa serve`'s continuous batcher); DDPM and DPM-Solver++ step
  with diffusers' own schedulers;
* :mod:`fasa.sampling.schedule`: the checks of a step count and of a schedule, for every sampler;
* :mod:`fasa.sampling.samplers`: :class:`DiffusersSampler` (DDPM, DDIM, DPM-Solver++) and
  :class:`FlowMatchingSampler` (Euler), each taking ``num_steps`` on every call;
* :mod:`fasa.sampling.engines`: the denoiser call itself, in torch (eager or traced), ONNX
  Runtime or OpenVINO, chosen by name (``--engine`` on the commands that sample);
* :mod:`fasa.sampling.options`: those names, checked without torch.

``from fasa.sampling import X`` keeps working for every name the single module had; the samplers
load (and torch with them) on first use, so the command line's checks stay light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fasa.sampling.samplers import (
        SCHEDULER_NAMES,
        Denoiser,
        DiffusersSampler,
        FlowMatchingSampler,
        dynamic_threshold,
        fast_threshold_dpm_class,
        initial_noise,
        make_scheduler,
    )

__all__ = [
    "SCHEDULER_NAMES",
    "Denoiser",
    "DiffusersSampler",
    "FlowMatchingSampler",
    "dynamic_threshold",
    "fast_threshold_dpm_class",
    "initial_noise",
    "make_scheduler",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from fasa.sampling import samplers

        return getattr(samplers, name)
    raise AttributeError(f"module 'fasa.sampling' has no attribute {name!r}")
