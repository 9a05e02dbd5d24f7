"""The sequential paired procedure behind `fasa tune` (pure numpy, no torch, no simulator).

The question: which schedule with the fewest mean denoiser calls keeps the fixed-K baseline's
success, "kept" meaning that the paired success difference d = candidate - baseline (same env
seed, same sampler noise; d in {-1, 0, 1}) has a lower 95 % bound of at least ``-margin``?

**The procedure: betting confidence sequences with a weighted Bonferroni split, searched by
bisection** ("anytime-valid bisection").

* For each candidate c the pairs d_c,1, d_c,2, ... (episode i of c against episode i of the
  baseline) feed a one-sided test of H0: E[d] <= mu by betting (Waudby-Smith and Ramdas,
  "Estimating means of bounded random variables by betting", JRSS-B 2024): the wealth
  W_n(mu) = prod_i (1 + lambda_i (d_i - mu)) with lambda_i >= 0 chosen from d_1..d_i-1 only
  (predictable) is a nonnegative supermartingale under H0, so by Ville's inequality
  P(sup_n W_n(mu) >= 1/alpha_c) <= alpha_c, whatever the stopping rule. Rejecting every
  mu <= L gives a lower confidence sequence L_n; its running maximum is valid at every n
  at once. Kept: L >= -margin at some look.
* alpha_c: the family's alpha (5 %) split over the candidate set fixed before any episode
  (static N by its depth in the bisection tree over 1..K-1, weight 2^-depth; each adaptive
  candidate the root's weight), sum alpha_c = alpha. With a union bound over the candidates,
  P(any candidate whose true difference is below -margin is ever kept) <= alpha. This holds
  whatever the search looks at next, whenever it stops, however the candidates' outcomes
  depend on each other (they share the baseline's episodes), and whether or not success is
  monotone in N: the answer is always a kept candidate (or the baseline itself).
* Dropping a candidate (its upper bound below -margin, by the mirrored test at the
  unsplit alpha) or giving up on it at the pair cap only decides where the search goes
  next: an error there can make the answer slower, never unsafe.
* The search uses monotonicity in N only to choose what to test: bisection over the static
  N between the fastest dropped and the slowest kept (a candidate not kept is treated as
  too fast). :func:`monotonicity` checks the assumption on the episodes afterwards.
  Adaptive candidates run after the statics and win if kept at fewer mean calls.

Decisions are taken every ``block`` pairs; the test is valid at any look, so the block only
trades episodes (late stopping) against bookkeeping.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

ALPHA = 0.05
BET_CAP = 0.75
"""The largest bet lambda: with mu in [-1, MU_TOP] a factor 1 + lambda (d - mu) stays >= 1/16 > 0."""
MU_TOP = 0.25
"""Bounds are computed for mu in [-1, MU_TOP] (a lower bound above MU_TOP is reported as MU_TOP: smaller,
still valid); the margin must stay below it."""
FUTILITY_AFTER = 100
"""Pairs before the futility rule (:meth:`Wealth.reachable`) may stop testing a candidate."""
PRIOR_PAIRS = 2.0
"""Pseudo-pairs (mean 0, variance 1/4) the bet's mean and variance start from, so the first bets are modest."""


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

    def reachable(self, pairs: int, alpha: float, optimism: float = 3.0) -> bool:
        """Whether the lower test could still reject by ``pairs`` pairs if the remaining ones grew its wealth
        ``optimism`` times as fast as the pairs so far predict (the growth-optimal rate at the running mean and
        variance). A futility rule: it only decides where the search goes next, never what is kept."""
        mean = self.total / self.n
        var = max(self.squares / self.n - mean * mean, 1e-4)
        edge = mean + self.margin
        rate = edge * edge / (2 * (var + edge * edge)) if edge > 0 else 0.0
        return self.log_lower + optimism * rate * (pairs - self.n) >= math.log(1 / alpha)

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


def bisection_depths(steps: Sequence[int], base_steps: int) -> dict[int, int]:
    """Each static N's depth in the bisection tree over (0, K): the midpoint of an interval is tested
    before the midpoints of its halves. Steps the tree never reaches (not in ``steps``) take the next depth."""
    wanted = set(steps)
    depths: dict[int, int] = {}
    level = [(0, base_steps)]
    depth = 0
    while level and len(depths) < len(wanted):
        following = []
        for lo, hi in level:
            if hi - lo < 2:
                continue
            options = [n for n in sorted(wanted) if lo < n < hi and n not in depths]
            if not options:
                continue
            mid = min(options, key=lambda n: (abs(n - (lo + hi) / 2), n))
            depths[mid] = depth
            following += [(lo, mid), (mid, hi)]
        level, depth = following, depth + 1
    return depths


def alpha_split(statics: Sequence[int], adaptive: Sequence[str], base_steps: int, alpha: float = ALPHA) -> dict:
    """Each candidate's share of ``alpha``: weight 2^-depth for a static N (its depth in the bisection
    tree), 1 for an adaptive one, normalized to sum to ``alpha`` (a weighted Bonferroni split fixed
    before any episode runs)."""
    depths = bisection_depths(statics, base_steps)
    weights = {f"static-{n}": 2.0 ** -depths[n] for n in statics}
    weights.update({name: 1.0 for name in adaptive})
    total = sum(weights.values())
    return {name: alpha * w / total for name, w in weights.items()}


@dataclass
class Candidate:
    name: str
    calls: float | None
    """Mean denoiser calls per request: N for static-N, measured for an adaptive one (None before any)."""
    alpha: float
    d: list[float] = field(default_factory=list)
    """Paired differences, in pair order (episode 0, 1, ...)."""
    wealth: Wealth | None = None
    calls_sum: float = 0.0
    requests: int = 0
    status: str | None = None
    """None before its first decision, then ``kept``, ``dropped`` or ``open`` (:func:`decide`)."""
    looks: list[int] = field(default_factory=list)
    """The looks (pair counts) its decision was taken at, up to the deciding one."""
    note: str = ""
    """Why the search stopped testing it (kept, dropped, the pair cap, slower than the static answer)."""


@dataclass(frozen=True)
class Plan:
    """Everything that fixes the search before an episode runs (recorded, and repeated by a resumed run)."""

    base_steps: int
    statics: tuple[int, ...]
    adaptive: tuple[str, ...] = ()
    margin: float = 0.05
    alpha: float = ALPHA
    block: int = 10
    """Pairs between decisions."""
    max_pairs: int = 300
    """Pairs after which an undecided candidate counts as not kept."""
    max_episodes: int = 3000
    """All episodes of the search (baseline included); the search ends, answering with what is kept, at it."""

    def __post_init__(self) -> None:
        if not 0 < self.margin < MU_TOP:
            raise ValueError(f"margin must be in (0, {MU_TOP}) as a fraction, got {self.margin}")
        if not 0 < self.alpha < 1:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if self.block < 1 or self.max_pairs < 1 or self.max_episodes < 2:
            raise ValueError("block and max_pairs must be >= 1 and max_episodes >= 2")
        if not self.statics and not self.adaptive:
            raise ValueError("no candidates")
        if any(not 1 <= n < self.base_steps for n in self.statics):
            raise ValueError(f"static candidates must be in 1..{self.base_steps - 1}, got {list(self.statics)}")


@dataclass(frozen=True)
class Round:
    """The next decision's episodes: ``candidate`` at pairs [start, stop) and the baseline's missing ones."""

    candidate: str
    start: int
    stop: int
    baseline: tuple[int, ...]
    bracket: tuple[int, int]
    """(fastest static N not kept, slowest static N kept, K meaning none yet) while the statics are searched."""

    def jobs(self) -> list[tuple[str, int]]:
        return [("baseline", i) for i in self.baseline] + [(self.candidate, i) for i in range(self.start, self.stop)]


class Search:
    """The search as a state machine: ``next_round()`` says which episodes decide next, ``observe`` takes them.

    A pure function of the plan and the outcomes, so a resumed run replays its episodes through it and
    continues where it stopped.
    """

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        shares = alpha_split(plan.statics, plan.adaptive, plan.base_steps, plan.alpha)
        self.candidates = {
            f"static-{n}": Candidate(f"static-{n}", float(n), shares[f"static-{n}"]) for n in plan.statics
        }
        self.candidates.update({name: Candidate(name, None, shares[name]) for name in plan.adaptive})
        self.baseline: dict[int, bool] = {}
        self.outcomes: dict[str, dict[int, bool]] = {name: {} for name in self.candidates}
        self.lo, self.hi = 0, plan.base_steps
        self.current: str | None = None
        self.pending_adaptive = list(plan.adaptive)
        self.episodes = 0
        self.finished = False
        self.out_of_budget = False
        self._round: Round | None = None
        self._waiting: set[tuple[str, int]] = set()

    # -- the search ------------------------------------------------------------------
    def _next_static(self) -> str | None:
        options = [n for n in self.plan.statics if self.lo < n < self.hi]
        if not options:
            return None
        mid = (self.lo + self.hi) / 2
        return f"static-{min(options, key=lambda n: (abs(n - mid), n))}"

    def _answer_calls(self) -> float:
        """Mean calls of the best kept candidate so far (K: the baseline)."""
        kept = [c.calls for c in self.candidates.values() if c.status == "kept"]
        return min([float(self.plan.base_steps), *[k for k in kept if k is not None]])

    def _pick(self) -> str | None:
        static = self._next_static()
        if static is not None:
            return static
        while self.pending_adaptive:
            name = self.pending_adaptive[0]
            if not self.candidates[name].note:
                return name
            self.pending_adaptive.pop(0)
        return None

    def next_round(self) -> Round | None:
        """The next episodes to run, or None when the search has its answer."""
        if self.finished:
            return None
        if self._round is not None:
            return self._round
        if self.current is None:
            self.current = self._pick()
            if self.current is None:
                self.finished = True
                return None
        candidate = self.candidates[self.current]
        start = len(candidate.d)
        stop = min(start + self.plan.block, self.plan.max_pairs)
        missing = tuple(i for i in range(start, stop) if i not in self.baseline)
        if self.episodes + len(missing) + (stop - start) > self.plan.max_episodes:
            self.finished = self.out_of_budget = True
            self._settle(candidate, "the episode budget ran out")
            return None
        self._round = Round(self.current, start, stop, missing, (self.lo, self.hi))
        self._waiting = {job for job in self._round.jobs() if not self._has(*job)}
        if not self._waiting:  # a round whose episodes all ran before (shared baseline, a resumed run)
            self._decide(self._round)
            return self.next_round()
        return self._round

    def observe(self, mode: str, episode: int, success: bool, calls: float = 0.0, requests: int = 0) -> None:
        """One finished episode of the current round (any order within the round)."""
        target = self.baseline if mode == "baseline" else self.outcomes[mode]
        if episode not in target:
            self.episodes += 1
        target[episode] = bool(success)
        if mode != "baseline":
            candidate = self.candidates[mode]
            candidate.calls_sum += calls
            candidate.requests += requests
        self._waiting.discard((mode, episode))
        if self._round is not None and not self._waiting:
            self._decide(self._round)

    def _has(self, mode: str, episode: int) -> bool:
        return episode in (self.baseline if mode == "baseline" else self.outcomes[mode])

    def _decide(self, done: Round) -> None:
        self._round = None
        candidate = self.candidates[done.candidate]
        wins = self.outcomes[done.candidate]
        if candidate.wealth is None:
            candidate.wealth = Wealth(self.plan.margin)
        for i in range(len(candidate.d), done.stop):  # each round ends at a look: earlier looks were decided
            candidate.d.append(float(wins[i]) - float(self.baseline[i]))
            candidate.wealth.add(candidate.d[-1])
        if done.candidate in self.plan.adaptive and candidate.requests:
            candidate.calls = candidate.calls_sum / candidate.requests
        status = candidate.wealth.status(candidate.alpha, self.plan.alpha)
        candidate.status = status
        candidate.looks.append(done.stop)
        if status == "kept":
            self._settle(candidate, "kept")
        elif status == "dropped":
            self._settle(candidate, "dropped: its upper bound is below -margin")
        elif done.stop >= self.plan.max_pairs:
            self._settle(candidate, f"undecided at the pair cap ({self.plan.max_pairs}): not kept")
        elif done.stop >= FUTILITY_AFTER and not candidate.wealth.reachable(self.plan.max_pairs, candidate.alpha):
            self._settle(candidate, f"futile: not expected to be kept by the pair cap ({self.plan.max_pairs})")
        elif done.candidate in self.plan.adaptive and (candidate.calls or 0.0) >= self._answer_calls():
            self._settle(candidate, "no faster than the answer so far")

    def _settle(self, candidate: Candidate, note: str) -> None:
        candidate.note = note
        if candidate.name.startswith("static-") and candidate.name in self.candidates:
            n = int(candidate.name.removeprefix("static-"))
            if note == "kept":
                self.hi = min(self.hi, n)
            else:
                self.lo = max(self.lo, n)
        else:
            if candidate.name in self.pending_adaptive:
                self.pending_adaptive.remove(candidate.name)
        self.current = None

    # -- the answer ------------------------------------------------------------------
    def answer(self) -> str:
        """The kept candidate with the fewest mean calls ("baseline" if none is kept)."""
        best, best_calls = "baseline", float(self.plan.base_steps)
        for c in self.candidates.values():
            if c.status == "kept" and c.calls is not None and c.calls < best_calls:
                best, best_calls = c.name, c.calls
        return best

    def evidence(self, name: str) -> Bounds:
        """A candidate's decision with its bounds (computed once, for the report)."""
        c = self.candidates[name]
        return bounds(c.d, self.plan.margin, c.alpha, c.looks, self.plan.alpha)


def resume(search: Search, known: Mapping[tuple[str, int], tuple[bool, float, int]]) -> Round | None:
    """Feed ``search`` every known outcome its rounds ask for, in its own order, and return the first round
    with episodes still to run (None: the search is finished). ``known``: (mode, episode) -> (success, calls,
    requests), e.g. from a run folder's episodes.jsonl; a resumed run so continues exactly where it stopped."""
    while (step := search.next_round()) is not None:
        missing = [job for job in step.jobs() if job not in known]
        for job in step.jobs():
            if job in known and not search._has(*job):
                search.observe(*job, *known[job])
        if missing:
            return search.next_round()
    return None


def run_search(plan: Plan, outcome: Callable[[str, int], tuple[bool, float, int]]) -> Search:
    """Run the search to its end, asking ``outcome(mode, episode)`` for (success, calls, requests)."""
    search = Search(plan)
    while (step := search.next_round()) is not None:
        for mode, episode in step.jobs():
            search.observe(mode, episode, *outcome(mode, episode))
    return search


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


__all__ = [
    "ALPHA",
    "Bounds",
    "Candidate",
    "Plan",
    "Round",
    "Search",
    "alpha_split",
    "bisection_depths",
    "bounds",
    "Wealth",
    "decide",
    "monotonicity",
    "resume",
    "run_search",
]
