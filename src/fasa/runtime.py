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

The parts live in their own modules, and every name is importable from here too: the contract a policy implements
(:mod:`fasa.policy_protocol`), one request's retry, chunk check and timing (:mod:`fasa.request`), and the
denoiser-consistency probe, an add-on (:mod:`fasa.probe`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from fasa.config import FASAConfig
from fasa.controller import Decision, FASAController
from fasa.feedback import Feedback
from fasa.feedback_shapes import FeedbackShapes
from fasa.policy_protocol import (
    POLICY_DEFAULTS,
    POLICY_MEMBERS,
    Batching,
    BatchingPolicy,
    Encoding,
    FASAPolicy,
    missing_members,
    policy_batching,
    policy_option,
)
from fasa.probe import ProbedPolicy, ProbeOutcome, check_probe_host, probe_range, probed_sampling
from fasa.request import ActionResult, Guide, PendingRequest, accepts_guide, checked_chunk, rewinder


def _weights_identity(policy: Any, weights: Any, schedule: Any) -> tuple[str, str]:
    """(sha256, label) of the weights a schedule is checked against: ``weights`` (a checkpoint folder) where given,
    else the policy's ``state_dict`` (a torch module); a one-line UsageError for a policy that gives neither."""
    from fasa.errors import UsageError
    from fasa.schedule_file import folder_sha256, module_sha256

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
        check_probe_host(config, "FASAConfig.probe_tau", policy=policy)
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

        - other weights (:func:`~fasa.schedule_file.check_weights`): the policy's are identified from ``weights``
          (its checkpoint folder) where given, else from ``policy.state_dict()`` (a torch module); a policy that is
          neither cannot be checked and is refused too;
        - another sampler: a policy with ``use_sampler`` (fasa's DiffusionPolicy) is switched to the schedule's
          sampler and K first; one without must already sample with the schedule's (its ``sampler_name``,
          :data:`POLICY_DEFAULTS`' "own" where it names none).

        The schedule's K must be the policy's even with ``force``: the runtime scales FASA's range from it.
        """
        from fasa.errors import UsageError
        from fasa.schedule_file import check_weights, read_schedule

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

    def act(
        self, observation: Any, force: np.ndarray | None = None, generator: Any = None, *, guide: Guide | None = None
    ) -> ActionResult:
        """One action request: encode, decide the step count, denoise.

        Should the actions hold a NaN or inf, they are sampled once more at ``config.max_steps``
        with ``generator`` rewound to its state before the first sampling, so the retry draws the
        noise that a request decided at ``max_steps`` would have drawn (torch and numpy generators
        are rewound; None or any other generator runs on). ``retried``, ``steps`` and
        ``timing_ms["retry"]`` record it. Non-finite actions again raise FloatingPointError naming
        the request (counted from 0 since reset) and the step counts.

        ``guide`` (:class:`~fasa.request.Guide`, asynchronous execution): passed to the policy's ``generate``
        (and ``generate_probed``), which returns ``guide.length`` actions, inpainted toward its target where it has
        one; a policy whose ``generate`` takes no ``guide`` is a one-line UsageError. None: today's request.
        """
        if guide is not None:
            check_guided(self.policy, guide, probing=self.config.probe_tau is not None)
        pending = self.begin(observation, force)
        decision, encoding = pending.decision, pending.encoding
        rewind = rewinder(generator)
        if guide is None:
            probed = probed_sampling(self.policy, self.config, encoding, decision, generator)
        elif self.config.probe_tau is not None and not decision.fallback:  # probed_sampling, with the guide
            lo, hi = probe_range(self.config, decision)
            probed = self.policy.generate_probed(encoding, self.config.probe_tau, lo, hi, generator, guide=guide)
        else:
            probed = None
        if probed is not None:
            actions, probe = probed
        else:
            actions, probe = self._generate(encoding, pending.steps, generator, guide), None
        # offer times each sampling itself: from the decision, and the retry from the first offer
        shape = None if guide is None else (guide.length, *(self.chunk_shape or ())[1:])
        result = pending.offer(self._checked(actions, pending.label, shape), probe=probe)
        if result is None:
            rewind()
            result = pending.offer(
                self._checked(self._generate(encoding, pending.steps, generator, guide), pending.label, shape)
            )
        return result

    def _generate(self, encoding: Encoding, steps: int, generator: Any, guide: Guide | None) -> Any:
        """The policy's ``generate``, with ``guide`` only where there is one (a policy without the keyword runs)."""
        if guide is None:
            return self.policy.generate(encoding, steps, generator)
        return self.policy.generate(encoding, steps, generator, guide=guide)

    def _checked(self, actions: Any, request: str, guided: tuple[int, ...] | None = None) -> np.ndarray:
        """``actions`` checked against generate's contract (:func:`fasa.request.checked_chunk`); the first chunk
        sets the shape. A guided chunk (``guided``: its length and, once known, its action dims) has its own
        length and leaves the shape as it is."""
        if guided is not None:
            expected = guided if len(guided) == 2 else None
            actions = checked_chunk(actions, request, expected)
            if actions.shape[0] != guided[0]:
                raise ValueError(
                    f"{request}: generate returned {actions.shape[0]} actions; the guide asked {guided[0]}"
                )
            return actions
        actions = checked_chunk(actions, request, self.chunk_shape)
        self.chunk_shape = actions.shape
        return actions


def check_guided(policy: Any, guide: Guide, probing: bool = False) -> None:
    """A one-line UsageError where ``policy`` cannot take ``guide``: its ``generate`` has no ``guide`` keyword (it
    cannot return more than its chunk, nor inpaint), or (``probing``: a probe mode) its ``generate_probed`` has
    none."""
    from fasa.errors import UsageError

    name = type(policy).__name__
    if not accepts_guide(policy.generate):
        what = "cannot inpaint (--execution rtc)" if guide.inpaints else "cannot return actions past its chunk"
        raise UsageError(f"{name} {what}: its generate takes no guide keyword")
    probed = getattr(policy, "generate_probed", None)
    if probing and callable(probed) and not accepts_guide(probed):
        raise UsageError(f"{name}.generate_probed takes no guide keyword: run a mode without the probe")


__all__ = [
    "POLICY_DEFAULTS",
    "POLICY_MEMBERS",
    "ActionResult",
    "Batching",
    "BatchingPolicy",
    "Encoding",
    "FASAPolicy",
    "FASARuntime",
    "Guide",
    "PendingRequest",
    "ProbeOutcome",
    "ProbedPolicy",
    "missing_members",
    "policy_batching",
    "policy_option",
]
