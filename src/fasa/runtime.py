"""The wrapper that sits in a policy's inference loop.

One action request flows one way: observation -> the policy's own encoder (one call) ->
:class:`~fasa.feedback.Feedback` (visual feature from that same encoder output, force from
the robot, normalized proprio) -> :class:`~fasa.controller.FASAController` -> the policy's
sampler at the chosen step count -> actions, returned with the decision and the time spent
in each part. Pure Python: the policy brings its own tensors.

Each request's feedback is checked against the episode's first (:class:`~fasa.feedback_shapes.FeedbackShapes`):
a qpos that is not 1-D, a qvel of another shape, a force that is not 3 numbers per contact, or a shape that changes
inside an episode is a one-line ValueError, where :class:`~fasa.feedback.Feedback` alone would flatten it.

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
from fasa.feedback_shapes import FeedbackShapes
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
``generate_probed`` (:class:`ProbedPolicy`) and ``batching()`` (:class:`BatchingPolicy`: `fasa serve` denoises
its connections' samples together; without it a server runs one request at a time through
:meth:`FASARuntime.act`)."""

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
    request: int | None = None
    """The request's 0-based index since the runtime's last reset (None: not known, e.g. rebuilt from a reply)."""
    calls: int | None = None
    """Denoiser calls the request took in all, a first sampling that the retry replaced included (None: not
    known)."""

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


def _checked_chunk(actions: Any, request: str, expected: tuple[int, ...] | None) -> np.ndarray:
    """``actions`` if it is what ``generate`` promises (a 2-D float numpy array of the shape the policy's first
    chunk had), else a one-line error naming ``request`` ("request 3 since reset"): a tensor or a batch passed on
    would fail later, far away."""
    if not isinstance(actions, np.ndarray) or actions.ndim != 2 or not np.issubdtype(actions.dtype, np.floating):
        shape = getattr(actions, "shape", None)
        got = f"a {type(actions).__module__}.{type(actions).__name__}" + (f" of shape {tuple(shape)}" if shape else "")
        if isinstance(actions, np.ndarray):
            got = f"a {actions.dtype} numpy array of shape {actions.shape}"
        raise TypeError(
            f"{request}: generate returned {got}; it must return the chunk to execute as a "
            "float numpy array (actions, action_dim) (a torch tensor: .detach().cpu().numpy(); a batch: its row)"
        )
    if expected is not None and actions.shape != expected:
        raise ValueError(
            f"{request}: generate returned a chunk of shape {actions.shape}, the policy's first chunk had {expected}"
        )
    return actions


def _finite(actions: Any) -> bool:
    """No NaN or inf in ``actions``: a numpy array, or a tensor with ``isfinite()`` (torch), checked on its device."""
    isfinite = getattr(actions, "isfinite", None)
    if callable(isfinite):
        return bool(isfinite().all())
    return bool(np.isfinite(np.asarray(actions)).all())


class PendingRequest:
    """One request between its decision and its actions: the retry rule and the timing of
    :meth:`FASARuntime.act`, for whichever sampler denoises it.

    :meth:`FASARuntime.begin` makes one (the encoder once, the controller's decision). The caller samples
    ``steps`` denoising steps and hands the chunk to :meth:`offer`. A finite chunk gives the
    :class:`ActionResult`; a chunk holding NaN or inf gives None, and ``steps`` becomes ``max_steps``: the caller
    samples once more from the noise the first sampling drew, and a second bad chunk raises FloatingPointError.
    ``act`` samples with the policy's ``generate``, `fasa serve`'s continuous batcher with its batched denoiser,
    the LeRobot adapter with LeRobot's own loop (:mod:`fasa.adapters.lerobot`); all get their retry, their error
    text and their timing from here, so they cannot drift apart.
    """

    def __init__(
        self,
        request: int,
        encoding: Encoding,
        decision: Decision,
        max_steps: int,
        timing_ms: dict,
        started: float,
        name: str = "request",
    ) -> None:
        self.request = request
        """The request's 0-based index since reset (what errors name)."""
        self.label = f"{name} {request} since reset"
        """How errors name the request ("request 3 since reset"; a LeRobot wrapper's are "chunk 3 since reset")."""
        self.encoding = encoding
        self.decision = decision
        self.max_steps = max_steps
        self.steps = decision.steps
        """The step count the next sampling runs at: the decision's, then ``max_steps`` for the retry."""
        self.retried = False
        self.timing_ms = dict(timing_ms)
        self._started = started
        self._first: tuple[int, int, ProbeOutcome | None] | None = None
        """(steps, denoiser calls, probe) of the first sampling, once offered."""
        self._done = False
        self._mark = time.perf_counter()
        """When the sampling that the next :meth:`offer` hands over began, as far as this request knows: the
        decision, then the first offer."""

    def offer(
        self, actions: Any, denoise_ms: float | None = None, probe: ProbeOutcome | None = None
    ) -> ActionResult | None:
        """A sampled chunk and the milliseconds its sampling took (``probe``: the probe chose its step count).

        ``denoise_ms`` None: the time since the decision (the first sampling) or since the first offer (the retry),
        for a caller that samples on its own thread right after (a batching server passes its own measure, which
        leaves out the wait in its queue). ``actions`` may be a numpy array or a tensor (torch: checked on its own
        device); it is passed on as it is.

        Returns the request's result, or None when the chunk is not finite and the retry at ``max_steps`` is due;
        a non-finite retry raises FloatingPointError naming the request and both step counts.
        """
        if denoise_ms is None:
            denoise_ms = (time.perf_counter() - self._mark) * 1e3
        if self._done:
            raise RuntimeError(f"{self.label} already has its result")
        if self._first is None:
            steps = probe.steps if probe is not None else self.decision.steps
            calls = probe.calls if probe is not None else self.decision.steps
            self._first = (steps, calls, probe)
            self.timing_ms["denoise"] = float(denoise_ms)
            self.timing_ms["retry"] = 0.0
            if not _finite(actions):
                self.retried, self.steps = True, self.max_steps
                self._mark = time.perf_counter()
                return None
        else:
            self.timing_ms["retry"] = float(denoise_ms)
            if not _finite(actions):
                self._done = True
                raise FloatingPointError(
                    f"{self.label} sampled non-finite actions at {self._first[0]} steps "
                    f"and again at the retry with max_steps={self.max_steps}"
                )
        self._done = True
        first_steps, first_calls, first_probe = self._first
        self.timing_ms["total"] = (time.perf_counter() - self._started) * 1e3
        return ActionResult(
            actions=actions,
            decision=self.decision,
            timing_ms=self.timing_ms,
            retried=self.retried,
            steps=self.max_steps if self.retried else first_calls,
            probe=first_probe,
            request=self.request,
            calls=first_calls + (self.max_steps if self.retried else 0),
        )


def _weights_identity(policy: Any, weights: Any, schedule: Any) -> tuple[str, str]:
    """(sha256, label) of the weights a schedule is checked against: ``weights`` (a checkpoint folder) where given,
    else the policy's ``state_dict`` (a torch module); a one-line UsageError for a policy that gives neither."""
    from fasa.errors import UsageError
    from fasa.tuning.schedule import folder_sha256, module_sha256

    if weights is not None:
        return folder_sha256(weights), str(weights)
    if callable(getattr(policy, "state_dict", None)):
        return module_sha256(policy), f"the {type(policy).__name__} given"
    raise UsageError(
        f"{schedule}: cannot identify the weights of {type(policy).__name__} (not a torch module); "
        "pass weights=its checkpoint folder, or force=True"
    )


class FASARuntime:
    """Drives a :class:`FASAPolicy` with a FASA controller, one episode at a time."""

    def __init__(self, policy: FASAPolicy, config: FASAConfig | None = None, *, request_name: str = "request") -> None:
        """``request_name``: what errors call one request, "request 3 since reset" by default (a LeRobot wrapper's
        requests are its action chunks: "chunk 3 since reset")."""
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
        self.request_name = request_name
        self.chunk_shape: tuple[int, ...] | None = None
        """The shape of the policy's first chunk: every later one must have it."""
        self.feedback_shapes = FeedbackShapes()
        """The episode's feedback shapes, fixed by its first request."""

    @classmethod
    def from_schedule(
        cls, policy: FASAPolicy, path: str | Any, *, force: bool = False, weights: str | Any | None = None
    ) -> FASARuntime:
        """A runtime that runs the schedule `fasa tune` wrote to ``path`` (its schedule.json).

        A schedule is tuned for one policy's weights on one sampler: its step counts mean nothing for other
        weights, and another sampler's steps go another way. So, unless ``force``, each is refused with a one-line
        :class:`~fasa.errors.UsageError` naming both values:

        - other weights (:func:`~fasa.tuning.schedule.check_weights`): the policy's are identified from ``weights``
          (its checkpoint folder) where given, else from ``policy.state_dict()`` (a torch module); a policy that is
          neither cannot be checked and is refused too;
        - another sampler: a policy with ``use_sampler`` (fasa's DiffusionPolicy) is switched to the schedule's
          sampler and K first; one without must already sample with the schedule's (its ``sampler_name``,
          :data:`POLICY_DEFAULTS`' "own" where it names none).

        The schedule's K must be the policy's even with ``force``: the runtime scales FASA's range from it.
        """
        from fasa.errors import UsageError
        from fasa.tuning.schedule import check_weights, read_schedule

        schedule = read_schedule(path)
        name = type(policy).__name__
        if not force:
            digest, label = _weights_identity(policy, weights, schedule.path)
            check_weights(schedule, digest, label)
        tuned = (schedule.sampler, schedule.base_steps)
        switch = getattr(policy, "use_sampler", None)
        if callable(switch) and (policy_option(policy, "sampler_name"), policy.base_steps) != tuned:
            switch(*tuned)
        sampler = policy_option(policy, "sampler_name")
        if sampler != schedule.sampler and not force:
            how = "after use_sampler" if callable(switch) else "and has no use_sampler to switch"
            raise UsageError(
                f"{schedule.path} was tuned on sampler {schedule.sampler!r}; {name} samples with {sampler!r} {how}; "
                "tune it on this sampler, or pass force=True to run it anyway"
            )
        if policy.base_steps != schedule.base_steps:
            raise UsageError(
                f"{schedule.path} was tuned at K={schedule.base_steps}; {name} samples at K={policy.base_steps}"
            )
        return cls(policy, schedule.config)

    def reset(self) -> None:
        """Call at the start of every episode."""
        self.controller.reset()
        self.feedback_shapes.reset()
        self.requests = 0

    def decide(self, observation: Any, force: np.ndarray | None = None) -> tuple[Encoding, Decision, dict[str, float]]:
        """A request's first half: the policy's encoder once, then the controller's decision; counts the request.

        Returns the encoding, the decision and the milliseconds in ``encode`` and ``controller``.
        :meth:`begin` wraps it with the retry bookkeeping the request's sampling needs. Feedback whose shapes break
        :mod:`fasa.feedback_shapes`' rules, or differ from the episode's first request's, is a one-line ValueError.
        """
        clock = time.perf_counter
        request = self.requests
        self.requests += 1
        start = clock()
        encoding = self.policy.encode(observation)
        encoded = clock()
        self.feedback_shapes.check(
            f"{self.request_name} {request} since reset", encoding.qpos, encoding.qvel, encoding.vision, force
        )
        decision = self.controller.step(
            Feedback(qpos=encoding.qpos, qvel=encoding.qvel, vision=encoding.vision, force=force)
        )
        timing = {"encode": (encoded - start) * 1e3, "controller": (clock() - encoded) * 1e3}
        return encoding, decision, timing

    def begin(
        self, observation: Any, force: np.ndarray | None = None, *, started: float | None = None
    ) -> PendingRequest:
        """A request up to its sampling (:meth:`decide`), as a :class:`PendingRequest` that takes the sampled chunks.

        :meth:`act` samples with the policy's ``generate``; a server that batches requests samples elsewhere, the
        LeRobot adapter in LeRobot's own loop, and both hand their chunks to the same PendingRequest, so all retry
        and time a request alike. ``started``: the ``time.perf_counter()`` at which the request began, where the
        caller's own loop ran part of it before this call (its ``total`` counts from there; default: now).
        """
        started = time.perf_counter() if started is None else started
        request = self.requests
        encoding, decision, timing = self.decide(observation, force)
        return PendingRequest(
            request, encoding, decision, self.config.max_steps, timing, started, name=self.request_name
        )

    def act(self, observation: Any, force: np.ndarray | None = None, generator: Any = None) -> ActionResult:
        """One action request: encode, decide the step count, denoise.

        Should the actions hold a NaN or inf, they are sampled once more at ``config.max_steps``
        with ``generator`` rewound to its state before the first sampling, so the retry draws the
        noise that a request decided at ``max_steps`` would have drawn (torch and numpy generators
        are rewound; None or any other generator runs on). ``retried``, ``steps`` and
        ``timing_ms["retry"]`` record it. Non-finite actions again raise FloatingPointError naming
        the request (counted from 0 since reset) and the step counts.
        """
        pending = self.begin(observation, force)
        decision, encoding = pending.decision, pending.encoding
        rewind = _rewinder(generator)
        probe = None
        if self.config.probe_tau is not None and not decision.fallback:
            lo, hi = probe_range(self.config, decision)
            actions, probe = self.policy.generate_probed(encoding, self.config.probe_tau, lo, hi, generator)
        else:
            actions = self.policy.generate(encoding, pending.steps, generator)
        # offer times each sampling itself: from the decision, and the retry from the first offer
        result = pending.offer(self._checked(actions, pending.label), probe=probe)
        if result is None:
            rewind()
            result = pending.offer(
                self._checked(self.policy.generate(encoding, pending.steps, generator), pending.label)
            )
        return result

    def _checked(self, actions: Any, request: str) -> np.ndarray:
        """``actions`` checked against generate's contract (:func:`_checked_chunk`); the first chunk sets the shape."""
        actions = _checked_chunk(actions, request, self.chunk_shape)
        self.chunk_shape = actions.shape
        return actions
