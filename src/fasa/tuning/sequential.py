"""The sequential paired procedure behind `fasa tune` (pure numpy, no torch, no simulator).

The question: which schedule with the fewest mean denoiser calls keeps the fixed-K baseline's
success, "kept" meaning that the paired success difference d = candidate - baseline (same env
seed, same sampler noise; d in {-1, 0, 1}) has a lower 95 % bound of at least ``-margin``?

**The procedure: anytime-valid bisection**, betting confidence sequences searched by bisection
over N, with alpha split over the candidates that could be the search's first wrong keep.

* For each candidate c the pairs d_c,1, d_c,2, ... (episode i of c against episode i of the
  baseline) feed a one-sided test of H0: E[d] <= mu by betting (Waudby-Smith and Ramdas,
  "Estimating means of bounded random variables by betting", JRSS-B 2024): the wealth
  W_n(mu) = prod_i (1 + lambda_i (d_i - mu)) with lambda_i >= 0 chosen from d_1..d_i-1 only
  (predictable) is a nonnegative supermartingale under H0, so by Ville's inequality
  P(sup_n W_n(mu) >= 1/alpha_c) <= alpha_c, whatever the stopping rule. Kept: the test at
  mu = -margin rejects at some look (equivalently, the always-valid lower bound is >= -margin).
* The bisection walks the tree over the static N in 1..K-1 (the midpoint of (0, K) first, then
  the midpoint of the half the result points to): kept means go left (try fewer steps), any
  other exit go right. So the search only reaches a node in the *left* subtree of an ancestor
  after keeping that ancestor. The first candidate the search wrongly keeps (true difference
  below -margin) is therefore one whose left-ancestors were all rightly kept; two such
  candidates never lie in one another's left subtree. Call a set of nodes none of which lies in
  another's left subtree a left-antichain: the first wrong keep lies in the left-antichain of
  the wrongly keepable nodes, a set fixed by the truth alone.
* alpha_c: the statics' weights w_N are fixed before any episode so that every left-antichain
  sums to at most 1 (:func:`antichain_weights`); each adaptive candidate weighs as much as the
  root; alpha_c = alpha w_c / (1 + the adaptive weights). Union bound: P(the answer truly loses
  more than the margin) <= P(some candidate is wrongly kept) <= sum over that left-antichain of
  alpha_N, plus the adaptive shares, <= alpha. It holds whether or not success is monotone in
  N, however the candidates' outcomes depend on each other (they share the baseline's episodes),
  and whenever the search stops. A plain Bonferroni split over all K-1 statics would count
  every node; a left-antichain holds at most half of a complete tree's weight, so each static
  gets about twice the share, and a chain that only ever goes left (statics 8, 4, 2: a fixed
  sequence) gets the whole of alpha at every step.
* Dropping a candidate (its upper bound below -margin, by the mirrored test at the unsplit
  alpha), giving up on it (futility: not expected to be kept by the pair cap even at an edge
  1.5 standard errors above its estimate) or reaching the pair cap only decides where the
  search goes next: an error there can make the answer slower, never unsafe.
* The search uses monotonicity in N only to choose what to test: a candidate not kept is
  treated as too fast. :func:`monotonicity` checks the assumption on the episodes afterwards.
  Adaptive candidates run after the statics and win if kept at fewer mean calls.

Decisions are taken every ``block`` pairs; the test is valid at any look, so the block only
trades episodes (late stopping) against bookkeeping.

This module is the search (the bisection, the state machine a resumed run replays); the alpha split over
the bisection tree is :mod:`fasa.tuning.alpha_split`'s, the tests and their bounds :mod:`fasa.tuning.betting`'s,
the check of monotonicity on the episodes :mod:`fasa.tuning.monotonicity`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from fasa.tuning.alpha_split import (
    alpha_split,
    antichain_weights,
    bisection_depths,
    bisection_tree,
    heaviest_left_antichain,
    tree_root,
)
from fasa.tuning.betting import ALPHA, BET_CAP, MU_TOP, PRIOR_PAIRS, Bounds, Wealth, bounds, decide
from fasa.tuning.monotonicity import monotonicity

FUTILITY_AFTER = 20
"""Pairs before the futility rule (:meth:`Wealth.reachable`) may stop testing a candidate."""
FUTILITY_Z = 1.5
"""The futility rule's optimism: the edge it projects is this many standard errors above the estimate."""
PROCEDURE_VERSION = 2
"""schedule.json's ``search.procedure_version``: 1 split alpha over every node of the bisection tree (weight
2^-depth) and gave up on a candidate after 100 pairs at three times its growth rate; 2 splits it over the
left-antichains and gives up from 20 pairs (:data:`FUTILITY_Z`)."""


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
    split_over: tuple[tuple[int, ...], tuple[str, ...]] | None = None
    """(statics, adaptive) that alpha is split over when that set is larger than the candidates searched: a replay
    of a sweep searches the sweep's N but prices each at the share tune's full candidate set would give it. None:
    the candidates themselves (what `fasa tune` does, and what the guarantee is stated for)."""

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
        statics, adaptive = plan.split_over or (plan.statics, plan.adaptive)
        shares = alpha_split(statics, adaptive, plan.base_steps, plan.alpha)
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
        elif done.stop >= FUTILITY_AFTER and not candidate.wealth.reachable(
            self.plan.max_pairs, candidate.alpha, FUTILITY_Z
        ):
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


__all__ = [
    "ALPHA",
    "BET_CAP",
    "MU_TOP",
    "PRIOR_PAIRS",
    "Bounds",
    "Candidate",
    "FUTILITY_AFTER",
    "FUTILITY_Z",
    "PROCEDURE_VERSION",
    "Plan",
    "Round",
    "Search",
    "alpha_split",
    "bisection_depths",
    "bounds",
    "Wealth",
    "antichain_weights",
    "bisection_tree",
    "decide",
    "heaviest_left_antichain",
    "monotonicity",
    "resume",
    "run_search",
    "tree_root",
]
