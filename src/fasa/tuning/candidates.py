"""The adaptive candidates `fasa tune` tests beside every static N unless told otherwise (``--candidates``)."""

from __future__ import annotations

import math


def default_adaptive(base_steps: int, sampler: str, stats: dict | None, policy_format: str) -> tuple[str, ...]:
    """fasa-plus with a floor of ceil(K/4) steps and the probe (``fasa-plus-probe[min=F]``): where the policy
    has the MotionIndex statistics fasa-plus needs, and a floor of 3 at least (a 2-step DDIM run ends at t = 0)."""
    if not stats or policy_format != "fasa" or base_steps < 4:
        return ()
    floor = max(3, math.ceil(base_steps / 4))
    return (f"fasa-plus-probe[min={floor}]",) if floor < base_steps else ()


__all__ = ["default_adaptive"]
