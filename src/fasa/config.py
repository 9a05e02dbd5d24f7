"""FASA's configuration: one frozen dataclass, validated up front.

Pure Python; importing it pulls in no numerical library.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

MODES = ("full", "range_only", "step_only", "baseline")
ON_INVALID = ("fallback", "raise")


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"FASAConfig.{name} must be finite, got {name}={value!r}")


@dataclass(frozen=True)
class FASAConfig:
    """How FASA chooses the number of denoising steps of each action request.

    Fields left at ``None`` are derived from ``base_steps`` in ``__post_init__``, so a
    config built with only ``base_steps`` is the paper's setting.
    """

    base_steps: int
    """K, the policy's own fixed number of denoising steps (FASARuntime refuses a K other than its policy's)."""
    mode: str = "full"
    """``full`` (both adaptors), ``range_only``, ``step_only`` (the paper's ablations) or ``baseline``
    (always max_steps, K by default; with ``min_steps=1, max_steps=N`` a fixed-N schedule)."""
    min_steps: int | None = None
    """Lowest step count FASA may pick; default ``max(1, ceil(0.1 * base_steps))``."""
    max_steps: int | None = None
    """Highest step count FASA may pick, and what the baseline and every fallback run; default ``base_steps``,
    so FASA is never slower per call. It may exceed ``base_steps`` (a fixed schedule above K)."""
    s_min0: float | None = None
    """Initial lower bound of the step range; default ``base_steps / 2``."""
    s_max0: float | None = None
    """Initial upper bound of the step range; default ``2 * s_min0`` (the paper's s_max^0 = 2 s_min^0)."""
    beta: float = 1.5
    """Offset of the range scale: alpha = weighted mean of the deltas + beta."""
    w_vision: float = 0.5
    """Weight of delta_vision = -cos(f_v,t, f_v,t-1) in alpha."""
    w_force: float = 0.5
    """Weight of delta_force = -cos(F_t, F_t-1) in alpha; 0 gives the paper's force-free variant."""
    ema: float = 0.5
    """lambda: the weight kept from the previous bound, b <- ema * b + (1 - ema) * alpha * b."""
    on_invalid: str = "fallback"
    """Non-finite feedback, or alpha, MotionIndex, s_opt or a bound turning non-finite: ``fallback`` (run
    max_steps, keep the state) or ``raise`` (ValueError)."""
    contact_threshold: float | None = None
    """Newtons. When set, a force below it counts as 'no contact' in the force cosine (None: plain cosine)."""
    motion_center: float = 0.0
    """The MotionIndex is centred on this before the sigmoid (0: the paper's sigmoid(MotionIndex))."""
    motion_scale: float = 1.0
    """... and divided by this (> 0; 1: the paper's sigmoid(MotionIndex))."""
    probe_tau: float | None = None
    """Not in the paper. When set, the denoiser-consistency probe (:mod:`fasa.probe`) picks each request's
    step count inside the decided range with this tau, in place of the step adaptor (None: no probe)."""

    def __post_init__(self) -> None:
        if isinstance(self.base_steps, bool) or not isinstance(self.base_steps, int) or self.base_steps < 1:
            raise ValueError(f"FASAConfig.base_steps must be an int >= 1, got {self.base_steps=}")
        if self.mode not in MODES:
            raise ValueError(f"FASAConfig.mode must be one of {MODES}, got {self.mode=}")
        if self.on_invalid not in ON_INVALID:
            raise ValueError(f"FASAConfig.on_invalid must be one of {ON_INVALID}, got {self.on_invalid=}")

        # Derived defaults: a frozen dataclass needs object.__setattr__ to fill them in.
        if self.min_steps is None:
            object.__setattr__(self, "min_steps", max(1, math.ceil(0.1 * self.base_steps)))
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", self.base_steps)
        if self.s_min0 is None:
            object.__setattr__(self, "s_min0", self.base_steps / 2)
        if self.s_max0 is None:
            object.__setattr__(self, "s_max0", 2 * self.s_min0)

        for name in ("min_steps", "max_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FASAConfig.{name} must be an int >= 1, got {name}={value!r}")
        if self.min_steps > self.max_steps:
            raise ValueError(f"FASAConfig.min_steps must be <= max_steps, got {self.min_steps=} > {self.max_steps=}")
        for name in ("s_min0", "s_max0", "beta", "w_vision", "w_force", "ema", "motion_center", "motion_scale"):
            _finite(name, float(getattr(self, name)))
        if self.s_min0 <= 0:
            raise ValueError(f"FASAConfig.s_min0 must be > 0, got {self.s_min0=}")
        if self.s_max0 < self.s_min0:
            raise ValueError(f"FASAConfig.s_max0 must be >= s_min0, got {self.s_max0=} < {self.s_min0=}")
        if self.w_vision < 0 or self.w_force < 0:
            raise ValueError(f"FASAConfig weights must be >= 0, got {self.w_vision=}, {self.w_force=}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"FASAConfig.ema must be in [0, 1), got {self.ema=}")
        if self.motion_scale <= 0:
            raise ValueError(f"FASAConfig.motion_scale must be > 0, got {self.motion_scale=}")
        if self.contact_threshold is not None:
            _finite("contact_threshold", float(self.contact_threshold))
            if self.contact_threshold < 0:
                raise ValueError(f"FASAConfig.contact_threshold must be >= 0, got {self.contact_threshold=}")

        if self.probe_tau is not None:
            _finite("probe_tau", float(self.probe_tau))
            if self.probe_tau <= 0:
                raise ValueError(f"FASAConfig.probe_tau must be > 0, got {self.probe_tau=}")

    def clip(self, value: float) -> float:
        """clip(x) = min(max(x, min_steps), max_steps)."""
        return min(max(value, self.min_steps), self.max_steps)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> FASAConfig:
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"FASAConfig got unknown fields {sorted(unknown)}")
        return cls(**data)
