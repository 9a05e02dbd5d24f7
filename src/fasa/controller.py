"""The FASA step controller: feedback in, a step count out (pure numpy).

Per control step t (counted in accepted ``step`` calls since ``reset``):

1. range adaptor: alpha_t = sum_i w_i delta_i / sum_i w_i + beta, with delta_vision =
   -cos(f_v,t, f_v,t-1) and delta_force = -cos(F_t, F_t-1) over the signals present now
   and at the previous step (alpha = 1 on the first step, or with no signal); each bound
   b of [s_min, s_max] becomes clip(ema * b + (1 - ema) * alpha * b);
2. step adaptor: MotionIndex_t = |qdot_t| + |q_t - q_t-1| and
   s_opt = s_min + (s_max - s_min) * sigmoid((MotionIndex - center) / scale);
3. steps = clip(round(s_opt)) (``range_only``: clip(round(s_max)); ``baseline``: max_steps, K by default).

Invalid feedback (a NaN or inf in it, or finite feedback whose alpha, MotionIndex, s_opt or
bounds come out non-finite) changes nothing: the request runs ``max_steps`` and the state
stays as it was (``on_invalid="raise"`` raises a ValueError instead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fasa.config import FASAConfig
from fasa.feedback import Feedback, contact_cosine, cosine, motion_index


@dataclass(frozen=True)
class Decision:
    """What the controller chose for one action request, and why."""

    steps: int
    """Denoising steps to run for this request."""
    s_min: float
    s_max: float
    """The step range after this step's range update."""
    alpha: float
    """The range scale alpha_t (NaN on a fallback)."""
    motion_index: float
    """MotionIndex_t (NaN on a fallback)."""
    s_opt: float
    """The continuous step count before rounding and clipping."""
    fallback: bool = False
    """True when the feedback was invalid and ``steps`` is the safe ``max_steps``."""
    delta_vision: float | None = None
    delta_force: float | None = None
    """The change signals that entered alpha (None where absent)."""


def _round_half_up(value: float) -> int:
    return math.floor(value + 0.5)


def _sigmoid(x: float) -> float:
    # Two branches so that neither overflows exp() for large |x|; an infinite x (a huge MotionIndex over a tiny
    # scale) saturates to 0 or 1, the limit, rather than counting as invalid.
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    z = math.exp(x)
    return z / (1.0 + z)


class FASAController:
    """Chooses the number of denoising steps of each request from feedback.

    One controller follows one episode of one robot: call :meth:`reset` at the start of
    every episode and :meth:`step` once per action request.
    """

    def __init__(self, config: FASAConfig) -> None:
        if not isinstance(config, FASAConfig):
            raise TypeError(f"FASAController needs a FASAConfig, got {type(config).__name__}")
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Start an episode: bounds back to their initial values, no previous feedback."""
        cfg = self.config
        self.s_min = cfg.clip(cfg.s_min0)
        self.s_max = cfg.clip(cfg.s_max0)
        self.t = 0
        self._previous: Feedback | None = None
        self._dims: dict[str, int] = {}

    def _check_dims(self, feedback: Feedback) -> None:
        for name in ("vision", "force", "qpos", "qvel"):
            value = getattr(feedback, name)
            if value is None:
                continue
            expected = self._dims.get(name)
            if expected is not None and value.size != expected:
                raise ValueError(
                    f"Feedback.{name} changed dimension inside an episode: {expected} before, {value.size} now "
                    "(call reset() between episodes)"
                )

    def _remember_dims(self, feedback: Feedback) -> None:
        for name in ("vision", "force", "qpos", "qvel"):
            value = getattr(feedback, name)
            if value is not None:
                self._dims.setdefault(name, value.size)

    def _alpha(self, feedback: Feedback) -> tuple[float, float | None, float | None]:
        previous = self._previous
        if previous is None:
            return 1.0, None, None
        cfg = self.config
        delta_vision = delta_force = None
        weighted, weights = 0.0, 0.0
        if feedback.vision is not None and previous.vision is not None:
            delta_vision = -cosine(feedback.vision, previous.vision)
            weighted += cfg.w_vision * delta_vision
            weights += cfg.w_vision
        if feedback.force is not None and previous.force is not None:
            delta_force = -contact_cosine(feedback.force, previous.force, cfg.contact_threshold)
            weighted += cfg.w_force * delta_force
            weights += cfg.w_force
        if weights == 0.0:
            return 1.0, delta_vision, delta_force
        return weighted / weights + cfg.beta, delta_vision, delta_force

    def _invalid(self, reason: str) -> Decision:
        if self.config.on_invalid == "raise":
            raise ValueError(reason)
        # Leave every piece of state as it was, so the next valid step continues as if
        # this one never came; the safe choice for this request is the most steps.
        return Decision(
            steps=self.config.max_steps,
            s_min=self.s_min,
            s_max=self.s_max,
            alpha=math.nan,
            motion_index=math.nan,
            s_opt=float(self.config.max_steps),
            fallback=True,
        )

    def step(self, feedback: Feedback) -> Decision:
        """Decide the step count of the next request; updates the controller's state."""
        cfg = self.config
        self._check_dims(feedback)
        bad_field = feedback.first_non_finite()
        if bad_field is not None:
            return self._invalid(f"Feedback.{bad_field} holds a non-finite value (NaN or inf)")

        # Everything below is a candidate until all of it is known to be finite.
        alpha, delta_vision, delta_force = self._alpha(feedback)
        s_min, s_max = self.s_min, self.s_max
        if cfg.mode in ("full", "range_only"):
            keep = cfg.ema
            s_min = cfg.clip(keep * s_min + (1 - keep) * alpha * s_min)
            s_max = cfg.clip(keep * s_max + (1 - keep) * alpha * s_max)

        previous_qpos = None if self._previous is None else self._previous.qpos
        motion = motion_index(feedback.qpos, feedback.qvel, previous_qpos)
        s_opt = s_min + (s_max - s_min) * _sigmoid((motion - cfg.motion_center) / cfg.motion_scale)

        candidate = {"alpha": alpha, "MotionIndex": motion, "s_opt": s_opt, "s_min": s_min, "s_max": s_max}
        for name, value in candidate.items():
            if not math.isfinite(value):
                return self._invalid(f"FASA's {name} became non-finite ({value}) on finite feedback")

        if cfg.mode == "baseline":
            steps = cfg.max_steps  # K by default; a fixed-N schedule moves it to N
        elif cfg.mode == "range_only":
            steps = int(cfg.clip(_round_half_up(s_max)))
        else:
            steps = int(cfg.clip(_round_half_up(s_opt)))

        self.s_min, self.s_max = s_min, s_max
        self._remember_dims(feedback)
        self._previous = feedback
        self.t += 1
        return Decision(
            steps=steps,
            s_min=s_min,
            s_max=s_max,
            alpha=alpha,
            motion_index=motion,
            s_opt=s_opt,
            fallback=False,
            delta_vision=delta_vision,
            delta_force=delta_force,
        )


def replay(config: FASAConfig, trace: list[Feedback]) -> list[Decision]:
    """Run a fresh controller over a recorded episode of feedback."""
    controller = FASAController(config)
    return [controller.step(feedback) for feedback in trace]


__all__ = ["Decision", "FASAController", "replay"]
