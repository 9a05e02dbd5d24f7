"""The checks every sampler makes of a step count and of the timesteps it gets, written once.

A step count comes from a request (FASA's controller, a client of `fasa serve`), so it is
checked where a sampler takes it: the per-request samplers of :mod:`fasa.sampling.samplers`
and the lanes of the server's continuous batcher call the same functions, and refuse the same
counts with the same messages.
"""

from __future__ import annotations

from typing import Any


def check_steps(num_steps: int, *, minimum: int = 1, maximum: int | None = None, why: str = "") -> int:
    """``num_steps`` if it is an int in [``minimum``, ``maximum``]; a ValueError that says why otherwise.

    ``why`` prefixes the message of a count below ``minimum`` (the probe needs two evaluations);
    ``maximum`` is a diffusion schedule's train timesteps, which no step count may exceed.
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < minimum:
        raise ValueError(f"{why}num_steps must be an int >= {minimum}, got {num_steps=!r}")
    if maximum is not None and num_steps > maximum:
        raise ValueError(f"num_steps={num_steps} exceeds the scheduler's {maximum} train timesteps")
    return num_steps


def set_timesteps(scheduler: Any, num_steps: int, device: Any = None) -> list:
    """``scheduler.set_timesteps(num_steps)`` on a checked count; its timesteps, as Python numbers.

    Refuses a schedule that repeats a timestep (diffusers' "linspace" and "leading" spacings do
    at some counts): DPM-Solver divides by the zero step between the two, and every sampler would
    spend a denoiser call on no progress. "trailing" never repeats.
    """
    check_steps(num_steps, maximum=int(scheduler.config.num_train_timesteps))
    scheduler.set_timesteps(num_steps, device=device)
    timesteps = scheduler.timesteps.tolist()
    if len(set(timesteps)) != len(timesteps):
        raise ValueError(
            f"{type(scheduler).__name__} repeats timesteps at num_steps={num_steps} "
            f"(timestep_spacing={scheduler.config.get('timestep_spacing')!r}); use 'trailing'"
        )
    return timesteps


__all__ = ["check_steps", "set_timesteps"]
