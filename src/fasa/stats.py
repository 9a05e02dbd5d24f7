"""Small statistics (pure numpy): the evaluation summaries, the report's tables and the tuner's simulation all
read them, so they live below all three rather than in the evaluation harness."""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score 95 % interval of a success rate (well-behaved at 0 % and 100 %)."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_difference(a: list[bool], b: list[bool], z: float = Z95) -> dict:
    """Mean of a_i - b_i over paired episodes with a normal 95 % interval of that mean.

    A difference of two successes lies in [-1, 1], so the interval is clipped to it; with a
    single pair there is no spread to estimate and the interval is all of [-1, 1] (never
    an infinity, which strict JSON readers refuse).
    """
    if len(a) != len(b):
        raise ValueError(f"paired samples must have equal length, got {len(a)} and {len(b)}")
    if not a:
        return {"mean": 0.0, "ci95": [0.0, 0.0], "pairs": 0}
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    mean = float(d.mean())
    if len(d) == 1:
        return {"mean": mean, "ci95": [-1.0, 1.0], "pairs": 1}
    half = z * d.std(ddof=1) / math.sqrt(len(d))
    return {"mean": mean, "ci95": [max(-1.0, mean - half), min(1.0, mean + half)], "pairs": len(d)}


def paired_between(lines: list[dict], a: str, b: str) -> dict:
    """Mode ``a``'s successes minus mode ``b``'s on the episodes both ran (a paired difference).

    ``lines``: episode lines (``mode``, ``episode``, ``success``), as episodes.jsonl holds them.
    """
    won = {mode: {x["episode"]: x["success"] for x in lines if x["mode"] == mode} for mode in (a, b)}
    common = sorted(set(won[a]) & set(won[b]))
    return paired_difference([won[a][i] for i in common], [won[b][i] for i in common])


def outcome(diff: dict) -> str:
    """``beats``, ``loses`` or ``ties`` (an interval that holds zero: no difference the run resolves)."""
    lo, hi = diff["ci95"]
    return "beats" if lo > 0 else "loses" if hi < 0 else "ties"
