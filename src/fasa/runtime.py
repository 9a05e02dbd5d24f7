"""The wrapper that sits in a policy's inference loop.

One action request flows one way: observation -> the policy's own encoder (one call) ->
:class:`~fasa.feedback.Feedback` (visual feature from that same encoder output, force from
the robot, normalized proprio) -> :class:`~fasa.controller.FASAController` -> the policy's
sampler at the chosen step count -> actions, returned with the decision and the time spent
in each part. Pure Python: the policy brings its own tensors.

The runtime never returns a non-finite action: a chunk holding NaN or inf is sampled once
more at ``max_steps`` from the same noise, and a second bad chunk raises FloatingPointError.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fasa.config import FASAConfig
from fasa.controller import Decision, FASAController
from fasa.feedback import Feedback
from fasa.probe import ProbeOutcome, probe_range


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


@runtime_checkable
class ProbedPolicy(FASAPolicy, Protocol):
    """A policy that can also let the denoiser-consistency probe pick the step count (``FASAConfig.probe_tau``)."""

    def generate_probed(
        self, encoding: Encoding, tau: float, lo: int, hi: int, generator: Any = None
    ) -> tuple[np.ndarray, ProbeOutcome]:
        """Sample an action chunk at the step count the probe picks in [lo, hi]."""


@dataclass
class ActionResult:
    """An action chunk with the decision that produced it and where the time went."""

    actions: np.ndarray
    decision: Decision
    timing_ms: dict[str, float] = field(default_factory=dict)
    """Milliseconds in ``encode``, ``controller``, ``denoise`` (the first sampling), ``retry`` (the second
    sampling, 0 when there was none) and their ``total``."""
    retried: bool = False
    """True when the first sampling held a NaN or inf and ``actions`` come from the retry at ``max_steps``."""
    steps: int | None = None
    """Denoiser calls behind ``actions``: ``decision.steps``, the probe's ``calls`` (its own two included), or
    ``max_steps`` after a retry (None: decision.steps)."""
    probe: ProbeOutcome | None = None
    """What the denoiser-consistency probe measured and chose (None: no probe ran)."""

    def __post_init__(self) -> None:
        if self.steps is None:
            self.steps = self.decision.steps


def _rewinder(generator: Any) -> Callable[[], None]:
    """A function that puts ``generator`` back into its present state.

    torch.Generator (get_state/set_state) and numpy.random.Generator (bit_generator.state)
    are rewound; None, or any other object, is left to run on.
    """
    if hasattr(generator, "get_state") and hasattr(generator, "set_state"):
        state = generator.get_state()
        return lambda: generator.set_state(state)
    bit_generator = getattr(generator, "bit_generator", None)
    if bit_generator is not None:
        state = bit_generator.state

        def rewind() -> None:
            bit_generator.state = state

        return rewind
    return lambda: None


def _finite(actions: Any) -> bool:
    return bool(np.isfinite(np.asarray(actions)).all())


class FASARuntime:
    """Drives a :class:`FASAPolicy` with a FASA controller, one episode at a time."""

    def __init__(self, policy: FASAPolicy, config: FASAConfig | None = None) -> None:
        if not isinstance(policy, FASAPolicy):
            raise TypeError(f"{type(policy).__name__} does not implement FASAPolicy (base_steps, encode, generate)")
        config = config if config is not None else FASAConfig(base_steps=policy.base_steps)
        # K is the policy's own: a config with another K would scale FASA's range from the wrong
        # baseline. A fixed-N schedule keeps K and sets mode="baseline", min_steps=1, max_steps=N.
        if config.base_steps != policy.base_steps:
            raise ValueError(
                f"FASAConfig.base_steps={config.base_steps} differs from the policy's base_steps={policy.base_steps}"
            )
        if config.probe_tau is not None and not isinstance(policy, ProbedPolicy):
            raise TypeError(f"FASAConfig.probe_tau is set but {type(policy).__name__} has no generate_probed")
        self.policy = policy
        self.config = config
        self.controller = FASAController(self.config)
        self.requests = 0
        """Action requests since the last reset (the next request's 0-based index)."""

    @classmethod
    def from_schedule(
        cls, policy: FASAPolicy, path: str | Any, *, force: bool = False, weights: str | Any | None = None
    ) -> FASARuntime:
        """A runtime that runs the schedule `fasa tune` wrote to ``path`` (its schedule.json).

        A schedule tuned for other weights than ``policy``'s is refused (a one-line
        :class:`~fasa.errors.UsageError` naming both) unless ``force``: the weights are identified from
        ``policy.state_dict()`` (a torch module), or from ``weights`` (the policy's checkpoint folder) for a
        policy that is not one. A policy with ``use_sampler`` (fasa's DiffusionPolicy) is switched to the
        schedule's sampler and K; any other must already sample at the schedule's K.
        """
        from fasa.errors import UsageError
        from fasa.tuning.schedule import check_weights, folder_sha256, module_sha256, read_schedule

        schedule = read_schedule(path)
        if not force:
            if weights is not None:
                digest, label = folder_sha256(weights), str(weights)
            elif hasattr(policy, "state_dict"):
                digest, label = module_sha256(policy), f"the {type(policy).__name__} given"
            else:
                raise UsageError(
                    f"{schedule.path}: cannot identify the weights of {type(policy).__name__} (not a torch module); "
                    "pass weights=its checkpoint folder, or force=True"
                )
            check_weights(schedule, digest, label)
        own = (getattr(policy, "sampler_name", None), policy.base_steps)
        if hasattr(policy, "use_sampler") and own != (schedule.sampler, schedule.base_steps):
            policy.use_sampler(schedule.sampler, schedule.base_steps)
        if policy.base_steps != schedule.base_steps:
            raise UsageError(
                f"{schedule.path} was tuned at K={schedule.base_steps}; {type(policy).__name__} samples at "
                f"K={policy.base_steps}"
            )
        return cls(policy, schedule.config)

    def reset(self) -> None:
        """Call at the start of every episode."""
        self.controller.reset()
        self.requests = 0

    def decide(self, observation: Any, force: np.ndarray | None = None) -> tuple[Encoding, Decision, dict[str, float]]:
        """A request's first half: the policy's encoder once, then the controller's decision; counts the request.

        Returns the encoding, the decision and the milliseconds in ``encode`` and ``controller``.
        :meth:`act` samples next; a server that batches requests samples elsewhere.
        """
        clock = time.perf_counter
        self.requests += 1
        start = clock()
        encoding = self.policy.encode(observation)
        encoded = clock()
        decision = self.controller.step(
            Feedback(qpos=encoding.qpos, qvel=encoding.qvel, vision=encoding.vision, force=force)
        )
        timing = {"encode": (encoded - start) * 1e3, "controller": (clock() - encoded) * 1e3}
        return encoding, decision, timing

    def act(self, observation: Any, force: np.ndarray | None = None, generator: Any = None) -> ActionResult:
        """One action request: encode, decide the step count, denoise.

        Should the actions hold a NaN or inf, they are sampled once more at ``config.max_steps``
        with ``generator`` rewound to its state before the first sampling, so the retry draws the
        noise that a request decided at ``max_steps`` would have drawn (torch and numpy generators
        are rewound; None or any other generator runs on). ``retried``, ``steps`` and
        ``timing_ms["retry"]`` record it. Non-finite actions again raise FloatingPointError naming
        the request (counted from 0 since reset) and the step counts.
        """
        clock = time.perf_counter
        request = self.requests
        start = clock()
        encoding, decision, timing = self.decide(observation, force)
        decided = clock()
        rewind = _rewinder(generator)
        probe = None
        if self.config.probe_tau is not None and not decision.fallback:
            lo, hi = probe_range(self.config, decision)
            actions, probe = self.policy.generate_probed(encoding, self.config.probe_tau, lo, hi, generator)
            steps = probe.calls
        else:
            actions = self.policy.generate(encoding, decision.steps, generator)
            steps = decision.steps
        denoised = clock()
        retried = not _finite(actions)
        if retried:
            rewind()
            steps = self.config.max_steps
            actions = self.policy.generate(encoding, steps, generator)
            if not _finite(actions):
                first = probe.steps if probe is not None else decision.steps
                raise FloatingPointError(
                    f"request {request} since reset sampled non-finite actions at {first} steps "
                    f"and again at the retry with max_steps={steps}"
                )
        done = clock()
        timing = {
            **timing,
            "denoise": (denoised - decided) * 1e3,
            "retry": (done - denoised) * 1e3,
            "total": (done - start) * 1e3,
        }
        return ActionResult(
            actions=actions, decision=decision, timing_ms=timing, retried=retried, steps=steps, probe=probe
        )
