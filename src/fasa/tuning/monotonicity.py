"""The check of `fasa tune`'s one assumption on its own episodes: success does not fall as N grows."""

from __future__ import annotations

import math

import numpy as np


def monotonicity(outcomes: dict[str, dict[int, bool]], z: float = 1.959963984540054) -> dict:
    """Checks the search's assumption on the episodes: for every two static schedules run, N1 < N2, the
    paired difference N1 - N2 on the episodes both ran; a violation is one whose plain 95 % interval lies
    above 0 (the faster schedule significantly more successful)."""
    statics = sorted(
        (int(m.removeprefix("static-")), wins) for m, wins in outcomes.items() if m.startswith("static-") and wins
    )
    checked, violations = 0, []
    for i, (n1, a) in enumerate(statics):
        for n2, b in statics[i + 1 :]:
            common = sorted(set(a) & set(b))
            if len(common) < 2:
                continue
            d = np.array([float(a[k]) - float(b[k]) for k in common])
            half = z * d.std(ddof=1) / math.sqrt(len(d))
            checked += 1
            if d.mean() - half > 0:
                violations.append({"faster": n1, "slower": n2, "pairs": len(d), "diff": float(d.mean())})
    return {"pairs_checked": checked, "violations": violations, "monotone": not violations}


__all__ = ["monotonicity"]
