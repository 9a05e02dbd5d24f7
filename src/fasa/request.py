"""One action request between its decision and its actions: the retry rule, the chunk contract and the timing.

:class:`PendingRequest` is what :meth:`fasa.runtime.FASARuntime.begin` hands back: whoever samples the request
(the runtime's own ``act`` with the policy's ``generate``, `fasa serve`'s continuous batcher, the LeRobot adapter's
loop) offers it the chunk, and gets the :class:`ActionResult`, or the retry at ``max_steps`` from the same noise,
or the FloatingPointError after a second non-finite chunk.
"""

from __future__ import annotations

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


__all__ = ["ActionResult", "PendingRequest", "checked_chunk", "is_finite", "rewinder"]
