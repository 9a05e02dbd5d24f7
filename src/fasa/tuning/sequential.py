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

This module is the search (the alpha split, the bisection, the state machine a resumed run replays);
the tests and their bounds are :mod:`fasa.tuning.betting`'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from fasa.tuning.betting import ALPHA, BET_CAP, MU_TOP, PRIOR_PAIRS, Bounds, Wealth, bounds, decide

FUTILITY_AFTER = 100
"""Pairs before the futility rule (:meth:`Wealth.reachable`) may stop testing a candidate."""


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
    "BET_CAP",
    "MU_TOP",
    "PRIOR_PAIRS",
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
