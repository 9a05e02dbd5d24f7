"""The statistics of `fasa tune`'s search: betting confidence sequences for a paired success difference
(pure numpy).

For pairs d_1, d_2, ... in [-1, 1] (candidate minus baseline on the same episode), the wealth
W_n(mu) = prod_i (1 + lambda_i (d_i - mu)) with predictable bets lambda_i >= 0 is a nonnegative
supermartingale under H0: E[d] <= mu (Waudby-Smith and Ramdas, "Estimating means of bounded random
variables by betting", JRSS-B 2024), so by Ville's inequality it ever reaches 1/alpha with probability at
most alpha, whatever the stopping rule. :class:`Wealth` runs that test and its mirror at the margin pair by
pair; :func:`decide` and :func:`bounds` give a candidate's decision and its always-valid bounds.
What is tested when, and at which alpha, is :mod:`fasa.tuning.sequential`'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

ALPHA = 0.05
BET_CAP = 0.75
"""The largest bet lambda: with mu in [-1, MU_TOP] a factor 1 + lambda (d - mu) stays >= 1/16 > 0."""
MU_TOP = 0.25
"""Bounds are computed for mu in [-1, MU_TOP] (a lower bound above MU_TOP is reported as MU_TOP: smaller,
still valid); the margin must stay below it."""
PRIOR_PAIRS = 2.0
"""Pseudo-pairs (mean 0, variance 1/4) the bet's mean and variance start from, so the first bets are modest."""
FUTILITY_VAR_FLOOR = 0.01
"""The variance the futility rule's standard error assumes at least, so that a run of ties is not read as certainty."""


class Wealth:
    """The two tests at the margin, updated pair by pair.

    Lower side: W = prod (1 + lambda_i (d_i + margin)), a supermartingale while E[d] <= -margin. Upper side,
    mirrored: V = prod (1 + eta_i (-margin - d_i)), a supermartingale while E[d] >= -margin. The bets are
    aGRAPA's (Waudby-Smith and Ramdas, eq. 26): the growth-optimal (m - t) / (v + (m - t)^2) from the running
    mean m and variance v of the past pairs (``PRIOR_PAIRS`` pseudo-pairs of mean 0 and variance 1/4 first),
    clipped to [0, BET_CAP]; each uses d_1..d_i-1 only (predictable), which is what makes Ville's inequality hold.
    """

    def __init__(self, margin: float) -> None:
        self.margin = margin
        self.n = 0
        self.total = 0.0
        self.squares = 0.0
        self.log_lower = 0.0
        self.log_upper = 0.0
        self.lower_bets: list[float] = []
        self.upper_bets: list[float] = []

    def _bet(self, total: float, target: float) -> float:
        count = self.n + PRIOR_PAIRS
        mean = total / count
        var = max((self.squares + PRIOR_PAIRS * 0.25) / count - mean * mean, 1e-4)
        edge = mean - target
        return min(max(edge / (var + edge * edge), 0.0), BET_CAP)

    def add(self, d: float) -> None:
        lam, eta = self._bet(self.total, -self.margin), self._bet(-self.total, self.margin)
        self.lower_bets.append(lam)
        self.upper_bets.append(eta)
        self.log_lower += math.log1p(lam * (d + self.margin))
        self.log_upper += math.log1p(eta * (-self.margin - d))
        self.n += 1
        self.total += d
        self.squares += d * d

    def reachable(self, pairs: int, alpha: float, z: float = 1.5) -> bool:
        """Whether the lower test could still reject by ``pairs`` pairs if the remaining ones grew its wealth at
        the growth-optimal rate of an edge ``z`` standard errors above the running estimate (optimism that
        shrinks as pairs accrue). A futility rule: it only decides where the search goes next, never what is kept.
        """
        mean = self.total / self.n
        var = max(self.squares / self.n - mean * mean, 1e-4)
        edge = mean + self.margin + z * math.sqrt(max(var, FUTILITY_VAR_FLOOR) / self.n)
        # the growth-optimal rate, at most what any bet can earn a pair at that mean edge (by Jensen, the wealth
        # grows by at most log(1 + BET_CAP edge) a pair): a run of ties cannot promise more than ties pay
        rate = min(edge * edge / (2 * (var + edge * edge)), math.log1p(BET_CAP * edge)) if edge > 0 else 0.0
        return self.log_lower + rate * (pairs - self.n) >= math.log(1 / alpha)

    def status(self, alpha: float, drop_alpha: float) -> str:
        """``kept`` when the lower test rejects at level ``alpha``, ``dropped`` when the upper one does at
        ``drop_alpha``, else ``open``."""
        if self.log_lower >= math.log(1 / alpha):
            return "kept"
        if self.log_upper >= math.log(1 / drop_alpha):
            return "dropped"
        return "open"


@dataclass(frozen=True)
class Bounds:
    """What one candidate's pairs say so far."""

    pairs: int
    mean: float
    """The paired difference's estimate (candidate - baseline)."""
    lower: float
    """The always-valid lower bound at the candidate's alpha (running maximum over the looks)."""
    upper: float
    """The always-valid upper bound at the drop alpha (running minimum over the looks)."""
    status: str
    """``kept`` (lower >= -margin), ``dropped`` (upper < -margin), ``open``."""
    look: int
    """The pairs at the look that decided (or the last look)."""


def _edge(reject: Callable[[float], bool], lo: float, hi: float) -> float:
    """The boundary of a rejected region that is an interval ending at ``lo`` (rejected) and not reaching
    ``hi`` (not rejected), bisected 30 times; the rejected end is returned, so the bound errs on the safe side."""
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if reject(mid):
            lo = mid
        else:
            hi = mid
    return lo


def decide(
    d: Sequence[float], margin: float, alpha: float, looks: Iterable[int], drop_alpha: float = ALPHA
) -> tuple[str, int]:
    """The first look (a pair count) that decides, and how: ``kept`` when the lower test at ``-margin``
    (level ``alpha``) rejects, ``dropped`` when the upper one (level ``drop_alpha``) does, else ``open``
    at the last look. ``margin`` is a fraction (0.05 = 5 points)."""
    looks = sorted(n for n in set(looks) if 1 <= n <= len(d))
    wealth = Wealth(margin)
    for n in looks:
        while wealth.n < n:
            wealth.add(float(d[wealth.n]))
        status = wealth.status(alpha, drop_alpha)
        if status != "open":
            return status, n
    return "open", looks[-1] if looks else 0


def bounds(d: Sequence[float], margin: float, alpha: float, looks: Iterable[int], drop_alpha: float = ALPHA) -> Bounds:
    """The decision (:func:`decide`) with its always-valid bounds: the lower one at ``alpha``, the upper one
    at ``drop_alpha``, each the running best over the looks up to the deciding one.

    Both tests bet as tuned for the margin, so the wealth is monotone in mu and each rejected set is an
    interval: the lower bound is the largest mu that the lower test rejects (every mu below it is rejected
    too), and kept is exactly lower >= -margin.
    """
    d = np.asarray(d, dtype=float)
    status, look = decide(d, margin, alpha, looks, drop_alpha)
    if look == 0:
        return Bounds(0, 0.0, -1.0, 1.0, "open", 0)
    wealth = Wealth(margin)
    for x in d[:look]:
        wealth.add(float(x))
    lam_lo, lam_hi = np.array(wealth.lower_bets), np.array(wealth.upper_bets)
    keep_at, drop_at = math.log(1 / alpha), math.log(1 / drop_alpha)

    def lower_at(n: int) -> float:
        def reject(mu: float) -> bool:  # H0: E[d] <= mu
            return float(np.sum(np.log1p(lam_lo[:n] * (d[:n] - mu)))) >= keep_at

        if not reject(-1.0):
            return -1.0
        return MU_TOP if reject(MU_TOP) else _edge(reject, -1.0, MU_TOP)

    def upper_at(n: int) -> float:
        def reject(mu: float) -> bool:  # H0: E[d] >= mu
            return float(np.sum(np.log1p(lam_hi[:n] * (mu - d[:n])))) >= drop_at

        if not reject(1.0):
            return 1.0
        return -MU_TOP if reject(-MU_TOP) else _edge(reject, 1.0, -MU_TOP)

    used = [n for n in looks if 1 <= n <= look]
    lower = max(lower_at(n) for n in used)
    upper = min(upper_at(n) for n in used)
    if status == "kept":  # the bisection's tolerance must not move the bound back across the margin
        lower = max(lower, -margin)
    if status == "dropped":
        upper = min(upper, -margin)
    return Bounds(look, float(d[:look].mean()), lower, upper, status, look)


__all__ = [
    "ALPHA",
    "BET_CAP",
    "FUTILITY_VAR_FLOOR",
    "MU_TOP",
    "PRIOR_PAIRS",
    "Bounds",
    "Wealth",
    "bounds",
    "decide",
]
