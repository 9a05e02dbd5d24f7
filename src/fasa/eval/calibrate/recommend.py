"""From the measured deviations to a decision: each candidate's row, the range's fast end and its safe end,
which is what calibrate recommends."""

from __future__ import annotations

import math

import numpy as np

from fasa.eval.calibrate.measure import Measurement
from fasa.modes import is_adaptive

BOOTSTRAP_RESAMPLES = 2000
SAFE_TOLERANCE = 0.1
"""The safe end's tolerance on the upper 95 % end of mean deviation / noise_spread: the largest whose
answer was never faster than the simulator's fastest kept N on the fit split of
results/calibrate/validation.json (``mean_upper95``'s ``tolerance_chosen_on_fit``; a results test holds the two
together, so a new fit case that tightens it fails until this follows)."""


def _quantiles(values: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(np.mean(values)),
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
    }


def _relative_ci95(deviation: np.ndarray, spread: np.ndarray, episode: np.ndarray) -> list[float]:
    """95 % interval of mean deviation / mean noise_spread, resampling whole episodes (their requests
    are correlated, so resampling requests would claim more certainty than the episodes hold)."""
    episodes = int(episode.max()) + 1
    dev_sums = np.bincount(episode, weights=deviation, minlength=episodes)
    spread_sums = np.bincount(episode, weights=spread, minlength=episodes)
    rng = np.random.default_rng(0)
    counts = rng.multinomial(episodes, np.full(episodes, 1 / episodes), size=BOOTSTRAP_RESAMPLES)
    ratios = (counts @ dev_sums) / np.maximum(counts @ spread_sums, np.finfo(float).tiny)
    return [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]


def _ratio(value: float, scale: float) -> float:
    # a policy whose chunks ignore the noise has no spread: any deviation at all is then infinitely large
    if scale > 0:
        return value / scale
    return 0.0 if value == 0 else math.inf


def candidate_table(measurement: Measurement, configs: dict, tolerance: float) -> dict[str, dict]:
    """Per candidate: its steps, deviation (absolute and over noise_spread) and whether it qualifies."""
    spread = np.asarray(measurement.noise_spread)
    episode = np.asarray(measurement.episode)
    scale = float(np.mean(spread))
    table = {}
    for name, trace in measurement.traces.items():
        deviation = np.asarray(trace.deviation)
        absolute = _quantiles(deviation)
        relative = {key: _ratio(value, scale) for key, value in absolute.items()}
        table[name] = {
            "kind": "adaptive" if is_adaptive(name) else "static",
            "mean_steps": float(np.mean(trace.steps)),
            "steps_range": [int(min(trace.steps)), int(max(trace.steps))],
            "deviation": absolute,
            "relative": relative,
            "relative_mean_ci95": _relative_ci95(deviation, spread, episode) if scale > 0 else None,
            "within_tolerance": bool(relative["mean"] <= tolerance),
            "fallbacks": trace.fallbacks,
            "retries": trace.retries,
            "config": configs[name].to_dict(),
        }
    return table


def _choice(name: str, row: dict, base_steps: int) -> dict:
    choice = {
        "candidate": name,
        "kind": row["kind"],
        "mean_steps": row["mean_steps"],
        "step_ratio": base_steps / row["mean_steps"],
        "deviation": row["deviation"]["mean"],
        "relative_deviation": row["relative"]["mean"],
        "relative_mean_ci95": row["relative_mean_ci95"],
    }
    if row["kind"] == "static":
        choice["steps"] = row["config"]["max_steps"]
    else:
        choice["floor"] = row["config"]["min_steps"]
    return choice


def recommend(table: dict[str, dict], base_steps: int, kind: str | None = None) -> dict | None:
    """The fewest-mean-steps candidate (of ``kind``, or any) within tolerance; None where none is.

    Ties go to the smaller deviation, then to the name, so the choice never depends on the order.
    """
    rows = [
        (row["mean_steps"], row["relative"]["mean"], name)
        for name, row in table.items()
        if row["within_tolerance"] and (kind is None or row["kind"] == kind)
    ]
    if not rows:
        return None
    name = min(rows)[2]
    return _choice(name, table[name], base_steps)


def safe_end(table: dict[str, dict], base_steps: int) -> dict:
    """The fewest static N such that it and every slower static candidate have the upper 95 % end of their
    mean relative deviation at most SAFE_TOLERANCE (the policy's K where none is)."""
    statics = sorted((row["mean_steps"], name) for name, row in table.items() if row["kind"] == "static")
    safe = None
    for _, name in reversed(statics):
        row = table[name]
        upper = row["relative_mean_ci95"][1] if row["relative_mean_ci95"] else row["relative"]["mean"]
        if upper > SAFE_TOLERANCE:
            break
        safe = name
    if safe is None or table[safe]["mean_steps"] >= base_steps:
        return _keep_k(base_steps, "no static candidate is within the safe tolerance; keep the policy's K")
    return _choice(safe, table[safe], base_steps)


def _keep_k(base_steps: int, note: str) -> dict:
    return {
        "candidate": f"static-{base_steps}",
        "kind": "static",
        "mean_steps": float(base_steps),
        "step_ratio": 1.0,
        "deviation": 0.0,
        "relative_deviation": 0.0,
        "relative_mean_ci95": None,
        "steps": base_steps,
        "note": note,
    }
