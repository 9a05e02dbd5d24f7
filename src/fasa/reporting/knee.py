"""Below the knee: which schedules, with fewer steps than the baseline's K, keep the baseline's success."""

from __future__ import annotations

from fasa.modes import is_adaptive, parse_mode

KEPT_SUCCESS_FLOOR = -0.05
"""A schedule keeps the baseline's success when the lower 95 % bound of its paired difference
to the baseline is at least this (-5 points)."""


def schedule_steps(summary: dict, mode: str) -> float:
    """Mean denoiser calls per request of a mode (static-N: N; the baseline: K)."""
    return summary["modes"][mode]["mean_steps"]


def kept_success(summary: dict, mode: str) -> bool:
    """Whether ``mode`` keeps the baseline's success (the baseline keeps its own)."""
    if mode == "baseline":
        return True
    diff = summary["modes"][mode].get("success_diff_vs_baseline")
    return diff is not None and diff["ci95"][0] >= KEPT_SUCCESS_FLOOR


def fastest_kept(summary: dict) -> dict[str, str | None]:
    """The fewest-steps static and adaptive modes below the baseline's K that keep its success (None: none does)."""
    found: dict[str, str | None] = {"static": None, "adaptive": None}
    k = summary["modes"]["baseline"]["mean_steps"] if "baseline" in summary["modes"] else float("inf")
    for mode in summary["modes"]:
        kind = "adaptive" if is_adaptive(mode) else "static" if parse_mode(mode).kind != "fixed" else None
        # a schedule at K steps or more is the baseline again, not a faster one
        if kind is None or schedule_steps(summary, mode) >= k or not kept_success(summary, mode):
            continue
        best = found[kind]
        if best is None or schedule_steps(summary, mode) < schedule_steps(summary, best):
            found[kind] = mode
    return found


def static_curve_at(summary: dict, statics: list[str], steps: float) -> float | None:
    """The static schedules' success, interpolated linearly in steps to ``steps`` (None outside the curve)."""
    points = sorted((schedule_steps(summary, m), summary["modes"][m]["success_rate"]) for m in statics)
    if "baseline" in summary["modes"]:
        points = sorted({*points, (schedule_steps(summary, "baseline"), summary["modes"]["baseline"]["success_rate"])})
    for (x0, y0), (x1, y1) in zip(points, points[1:], strict=False):
        if x0 <= steps <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (steps - x0) / (x1 - x0)
    return None
