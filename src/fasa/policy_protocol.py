"""What a policy implements so that FASA can drive it: the :class:`FASAPolicy` protocol (``base_steps``,
``encode``, ``generate``), the optional members the harness reads with their defaults, and the optional batching
capability `fasa serve` uses.

The denoiser-consistency probe's capability (``generate_probed``) belongs to the probe add-on:
:class:`fasa.probe.ProbedPolicy`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class Encoding:
    """One encoder forward of a policy: the denoiser's condition and FASA's signals from it."""

    condition: Any
    """Whatever the policy's denoiser is conditioned on (opaque to FASA)."""
    qpos: np.ndarray
    qvel: np.ndarray
    """Joint positions and velocities of the current step, normalized with the policy's statistics."""
    vision: np.ndarray | None = None
    """The policy's visual feature of the current step, taken from the same forward as ``condition``."""


@runtime_checkable
class FASAPolicy(Protocol):
    """What a policy implements so that FASA can drive it."""

    base_steps: int
    """The policy's own fixed number of denoising steps."""

    def encode(self, observation: Any) -> Encoding:
        """Run the observation encoder once."""

    def generate(self, encoding: Encoding, num_steps: int, generator: Any = None) -> np.ndarray:
        """Sample an action chunk with ``num_steps`` denoising steps from an encoding."""


POLICY_DEFAULTS: dict[str, Any] = {
    "obs_horizon": 1,
    "uses_images": False,
    "image_size": None,
    "obs_dim": None,
    "action_shape": None,
    "sampler_name": "own",
    "fasa_stats": None,
    "engine": "eager",
    "onehot_tasks": None,
}
"""The optional members a policy may add to FASAPolicy's three, and the value the harness (`fasa eval`,
`fasa serve`, `fasa calibrate`) assumes for a policy without them:

- ``obs_horizon``: the observations a request sees; the harness passes the last ``obs_horizon`` states stacked,
  a float array (obs_horizon, obs_dim), the first state repeated at an episode's start.
- ``uses_images``: the observation is ``{"state": (obs_horizon, obs_dim), "rgb": uint8 (obs_horizon, S, S, 3)}``
  instead, with S = ``image_size``.
- ``obs_dim``: the state's length; `fasa serve` states it in its metadata and checks requests against it,
  `fasa calibrate` checks recordings against it (None: any length).
- ``action_shape``: (actions, action dims) of the chunk ``generate`` returns, all of which the harness executes
  (None: learned from a chunk).
- ``sampler_name``: the label runs record for the policy's sampler (its own, at ``base_steps``).
- ``fasa_stats``: the proprio statistics the fasa-plus modes centre the MotionIndex with (None: no such modes).
- ``engine``: the label runs record for what computes the denoiser.
- ``onehot_tasks``: a multi-task policy whose state ends with a one-hot over these task names.

Optional capabilities: ``use_sampler(name, base_steps)`` (then --sampler and --base-steps may switch it; without
it they must name its own), ``use_engine(name, device)`` (without it the policy runs as it is: --engine eager),
``generate_probed`` (:class:`fasa.probe.ProbedPolicy`) and ``batching()`` (:class:`BatchingPolicy`: `fasa serve`
denoises its connections' samples together; without it a server runs one request at a time through
:meth:`fasa.runtime.FASARuntime.act`)."""

POLICY_MEMBERS = ("base_steps", "encode", "generate")
"""FASAPolicy's required members."""


def missing_members(policy: Any) -> list[str]:
    """The FASAPolicy members ``policy`` lacks (``encode`` and ``generate`` must be callable, ``base_steps`` an
    int >= 1); empty for a policy the harness can run."""
    missing = [name for name in POLICY_MEMBERS if not hasattr(policy, name)]
    missing += [
        name for name in ("encode", "generate") if hasattr(policy, name) and not callable(getattr(policy, name))
    ]
    steps = getattr(policy, "base_steps", None)
    if "base_steps" not in missing and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        missing.append("base_steps (an int >= 1)")
    return missing


def policy_option(policy: Any, name: str) -> Any:
    """An optional member of ``policy`` (:data:`POLICY_DEFAULTS`), or the harness's default for it."""
    if name not in POLICY_DEFAULTS:
        raise KeyError(f"{name} is not an optional policy member (one of {sorted(POLICY_DEFAULTS)})")
    value = getattr(policy, name, None)
    return POLICY_DEFAULTS[name] if value is None else value


@dataclass(frozen=True)
class Batching:
    """What a policy hands the server's continuous batcher, which denoises many requests' samples at their
    own step counts in one denoiser call per iteration."""

    sampler: Any
    """A sampler of :mod:`fasa.sampling` (a DiffusersSampler of DDPM/DDIM/DPM-Solver++, or a FlowMatchingSampler)."""
    denoiser: Callable[[Any, Any, Any], Any]
    """``denoiser(x (B, H, A), t (B,), condition (B, ...))``, batched over its first dimension."""
    sample_shape: tuple[int, int]
    """(H, A): one sample's shape, without the batch dimension."""
    finish: Callable[[Any], np.ndarray]
    """A denoised sample (1, H, A) -> the action chunk ``generate`` would return for it."""
    timestep_dtype: Any = None
    """The dtype of the timesteps ``denoiser`` takes (None: the sampler's own)."""


@runtime_checkable
class BatchingPolicy(FASAPolicy, Protocol):
    """A policy whose samples `fasa serve` can denoise together with other connections'."""

    def batching(self) -> Batching:
        """The sampler, batched denoiser, sample shape and chunk function (read again when the engine changes)."""


def policy_batching(policy: Any) -> Batching | None:
    """``policy.batching()`` where the policy offers it, else None (the unbatched path)."""
    batching = getattr(policy, "batching", None)
    return batching() if callable(batching) else None


__all__ = [
    "POLICY_DEFAULTS",
    "POLICY_MEMBERS",
    "Batching",
    "BatchingPolicy",
    "Encoding",
    "FASAPolicy",
    "missing_members",
    "policy_batching",
    "policy_option",
]
