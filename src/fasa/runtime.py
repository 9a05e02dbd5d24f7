"""The wrapper that sits in a policy's inference loop.

One action request flows one way: observation -> the policy's own encoder (one call) ->
:class:`~fasa.feedback.Feedback` (visual feature from that same encoder output, force from
the robot, normalized proprio) -> :class:`~fasa.controller.FASAController` -> the policy's
sampler at the chosen step count -> actions, returned with the decision and the time spent
in each part. Pure Python: the policy brings its own tensors.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fasa.config import FASAConfig
from fasa.controller import Decision, FASAController
from fasa.feedback import Feedback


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


@dataclass
class ActionResult:
    """An action chunk with the decision that produced it and where the time went."""

    actions: np.ndarray
    decision: Decision
    timing_ms: dict[str, float] = field(default_factory=dict)
    """Milliseconds in ``encode``, ``controller``, ``denoise`` and their ``total``."""


class FASARuntime:
    """Drives a :class:`FASAPolicy` with a FASA controller, one episode at a time."""

    def __init__(self, policy: FASAPolicy, config: FASAConfig | None = None) -> None:
        if not isinstance(policy, FASAPolicy):
            raise TypeError(f"{type(policy).__name__} does not implement FASAPolicy (base_steps, encode, generate)")
        self.policy = policy
        self.config = config if config is not None else FASAConfig(base_steps=policy.base_steps)
        self.controller = FASAController(self.config)

    def reset(self) -> None:
        """Call at the start of every episode."""
        self.controller.reset()

    def act(self, observation: Any, force: np.ndarray | None = None, generator: Any = None) -> ActionResult:
        """One action request: encode, decide the step count, denoise."""
        clock = time.perf_counter
        start = clock()
        encoding = self.policy.encode(observation)
        encoded = clock()
        decision = self.controller.step(
            Feedback(qpos=encoding.qpos, qvel=encoding.qvel, vision=encoding.vision, force=force)
        )
        decided = clock()
        actions = self.policy.generate(encoding, decision.steps, generator)
        done = clock()
        timing = {
            "encode": (encoded - start) * 1e3,
            "controller": (decided - encoded) * 1e3,
            "denoise": (done - decided) * 1e3,
            "total": (done - start) * 1e3,
        }
        return ActionResult(actions=actions, decision=decision, timing_ms=timing)
