"""One action request between its decision and its actions: the retry rule, the chunk contract and the timing.

:class:`PendingRequest` is what :meth:`fasa.runtime.FASARuntime.begin` hands back: whoever samples the request
(the runtime's own ``act`` with the policy's ``generate``, `fasa serve`'s continuous batcher, the LeRobot adapter's
loop) offers it the chunk, and gets the :class:`ActionResult`, or the retry at ``max_steps`` from the same noise,
or the FloatingPointError after a second non-finite chunk.

**Asynchronous execution** (``fasa eval --delay D --execution E``) lives here too, below the runtime that passes it
on: :class:`Guide`, what a request asks of its chunk besides its step count, and the timing it follows, pure Python
so that the command line checks ``--delay`` and ``--execution`` without loading a policy. The delay D is counted in
control steps: a request's chunk is available D steps after the request, and the episode runs in its steps, so a
delayed run is as deterministic as one without (the simulator waits while the policy computes; the robot does not).
A request starts from the newest observation; a chunk's index i is the action meant for the i-th step after it.

- ``sync``: the robot holds (the env's :meth:`~fasa.envs.base.EnvAdapter.hold_action`) for the D steps, then runs
  the chunk from index 0: what a real robot does when it waits for its policy. The D steps count in the episode's
  steps and its time limit (``stall_steps``).
- ``naive``: the robot keeps executing the previous chunk during the D steps (its actions past the ``act_horizon``
  it would have run without delay), then the new chunk from index D, the index that matches the time it arrives
  (its first D actions, meant for steps already gone, are dropped).
- ``rtc``: naive's timing, and the new chunk is sampled so that its first D actions are the ones the robot ran
  meanwhile (a hard prefix) and the rest of its overlap with the previous chunk is pulled toward the previous chunk
  with real-time chunking's decaying soft mask (Black, Galliker, Levine 2025, arXiv 2506.07339; the weights are
  :func:`rtc_weights`, the inpainting :mod:`fasa.sampling.inpainting`).

Requests start every ``act_horizon`` steps (sync: every ``act_horizon + D``); the first request of an episode has no
previous chunk, so the robot holds for its D steps (``startup_steps``) and runs that chunk from index 0 in every
execution. At D = 0 there is nothing to wait for, no prefix and no overlap pull: every execution is today's
synchronous rollout, bit for bit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fasa.controller import Decision
from fasa.policy_protocol import Encoding
from fasa.probe import ProbeOutcome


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


def rewinder(generator: Any) -> Callable[[], None]:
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


def checked_chunk(actions: Any, request: str, expected: tuple[int, ...] | None) -> np.ndarray:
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


def is_finite(actions: Any) -> bool:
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
            if not is_finite(actions):
                self.retried, self.steps = True, self.max_steps
                self._mark = time.perf_counter()
                return None
        else:
            self.timing_ms["retry"] = float(denoise_ms)
            if not is_finite(actions):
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


EXECUTIONS = ("sync", "naive", "rtc")
"""The names ``--execution`` takes."""
NEUTRAL = {"delay": 0, "execution": "sync"}
"""The timing every run had before ``--delay``: run.json and the job dict record delay and execution only where
they differ from it, so that earlier runs' files and their resumes are unchanged."""


def delay_limit(pred_horizon: int, obs_horizon: int, act_horizon: int) -> int:
    """The largest delay a Diffusion Policy's window holds: ``pred_horizon - (obs_horizon - 1) - act_horizon``.

    The sampled window starts ``obs_horizon - 1`` steps before the newest observation; a chunk has to cover the
    ``act_horizon`` steps it is run for and the D steps of the next request's delay.
    """
    return pred_horizon - (obs_horizon - 1) - act_horizon


def check_timing(delay: Any, execution: Any, limit: int | None = None, where: str = "") -> None:
    """``--delay`` and ``--execution`` as one-line UsageErrors: a non-negative int, a known name, at most ``limit``
    (``where`` names what sets the limit: "checkpoints/PickCube-v1's pred_horizon 16 - ...")."""
    from fasa.errors import UsageError

    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
        raise UsageError(f"--delay must be an int >= 0 control steps, got {delay!r}")
    if execution not in EXECUTIONS:
        raise UsageError(f"--execution must be one of {EXECUTIONS}, got {execution!r}")
    if limit is not None and delay > limit:
        raise UsageError(f"--delay {delay} exceeds the limit {limit}{' (' + where + ')' if where else ''}")


def timing_fields(delay: int, execution: str) -> dict[str, Any]:
    """The entries run.json and a job record of a timing: none for the neutral one (:data:`NEUTRAL`)."""
    fields = {"delay": delay, "execution": execution}
    return {key: value for key, value in fields.items() if value != NEUTRAL[key]}


def rtc_weights(overlap: int, delay: int) -> np.ndarray:
    """Real-time chunking's soft mask over a chunk's first ``overlap`` indices (RTC, eq. 5), float64.

    With d = ``delay`` and the overlap ending at index n = ``overlap`` (the indices where the previous chunk has a
    prediction): ``W_i = 1`` for i < d (the actions run while the chunk was computed: frozen), then
    ``W_i = c_i (e^{c_i} - 1) / (e - 1)`` with ``c_i = (n - i) / (n - d + 1)`` for d <= i < n, decaying towards
    0 as i reaches the end of the previous chunk's prediction (it knew less of what comes there). RTC's ``H - s``
    is ``overlap`` here.
    """
    if not 0 <= delay <= overlap:
        raise ValueError(f"rtc_weights needs 0 <= delay <= overlap, got {delay=}, {overlap=}")
    weights = np.zeros(overlap)
    weights[:delay] = 1.0
    for i in range(delay, overlap):
        c = (overlap - i) / (overlap - delay + 1)
        weights[i] = c * math.expm1(c) / math.expm1(1.0)
    return weights


@dataclass(frozen=True)
class Guide:
    """What a request asks of a chunk besides its step count: how long, and which actions it should keep.

    Indices count from the step of the newest observation (the chunk's index 0), in the env's action units, as
    the chunk a policy returns. A policy that takes a guide (``generate(..., guide=...)``) returns ``length``
    actions, and, where ``target`` is given, samples them so that index i is pulled toward ``target[i]`` with
    weight ``weights[i]`` (1: equal to it; 0: free). The policy maps it into its own sample space (a Diffusion
    Policy: its normalized actions at their place in the prediction window).
    """

    length: int
    """Actions the chunk holds from index 0 (``act_horizon + D`` for naive, the whole window for rtc)."""
    target: np.ndarray | None = None
    """(n, act_dim) actions for the chunk's first n indices (None: nothing to inpaint)."""
    weights: np.ndarray | None = None
    """(n,) weights in [0, 1]: 1 for the actions already executed, RTC's decaying ones over the rest."""

    def __post_init__(self) -> None:
        if isinstance(self.length, bool) or not isinstance(self.length, int) or self.length < 1:
            raise ValueError(f"Guide.length must be an int >= 1, got {self.length!r}")
        if (self.target is None) != (self.weights is None):
            raise ValueError("Guide: target and weights come together")
        if self.target is not None:
            target, weights = np.asarray(self.target), np.asarray(self.weights)
            if target.ndim != 2 or weights.shape != (target.shape[0],) or target.shape[0] > self.length:
                raise ValueError(
                    f"Guide: target must be (n, act_dim) and weights (n,) with n <= length={self.length}, "
                    f"got {target.shape} and {weights.shape}"
                )
            if not (np.all(weights >= 0) and np.all(weights <= 1)):
                raise ValueError("Guide: weights must lie in [0, 1]")

    @property
    def inpaints(self) -> bool:
        """Whether the chunk is asked to keep any actions (else only its length is)."""
        return self.target is not None and bool(np.any(np.asarray(self.weights) > 0))


def accepts_guide(function: Any) -> bool:
    """Whether ``function`` (a policy's ``generate``, a runtime's ``act``) takes a ``guide`` keyword."""
    import inspect

    try:
        parameters = inspect.signature(function).parameters
    except (TypeError, ValueError):
        return False
    return "guide" in parameters or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())


__all__ = [
    "EXECUTIONS",
    "NEUTRAL",
    "ActionResult",
    "Guide",
    "PendingRequest",
    "accepts_guide",
    "check_timing",
    "checked_chunk",
    "delay_limit",
    "is_finite",
    "rewinder",
    "rtc_weights",
    "timing_fields",
]
