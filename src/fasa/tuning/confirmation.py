"""The confirmation that ends `fasa tune` (pure: no torch, no simulator).

The search picks its answer on the seeds it searched, so the answer's success there is biased upward: of
many candidates tried, the one that looked best is the one reported. Before a schedule is written as the
answer it is run once more beside the baseline on a fresh block of ``pairs`` paired episodes that no
decision of the search saw, and it stands only if that block's paired success difference has a plain 95 %
lower bound (normal, :func:`fasa.stats.paired_difference`) of at least ``-margin``. An answer that fails moves
to the next candidate the search kept with more mean calls, which is confirmed on a block of its own (each
attempt's seeds are new, so no attempt is decided on episodes that chose it); when none is left the answer is
the baseline, which needs no confirmation.

Error rate. The answer written is always a candidate the search kept, so the search's guarantee (the chance
that any candidate it keeps truly loses more than the margin is at most its alpha, :mod:`fasa.tuning.sequential`)
covers every answer a confirmation can fall back to: the confirmation only removes answers, it never adds one
the search did not keep, and the procedure's alpha stays its 5 %. What the confirmation adds is an independent
check: a wrong keep must also pass a fixed-size test at 2.5 % one-sided on disjoint seeds, and a right answer that
fails it costs speed, not safety.

Episodes. Attempt ``j`` runs episodes ``first + j * pairs`` .. ``first + (j + 1) * pairs - 1`` of the baseline and
of its candidate, where ``first`` is the search's pair cap: the search never runs an episode at or past its cap,
so the blocks are disjoint from its episodes and from each other, and episode ``i`` keeps its seed ``SEED + i``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from fasa.stats import paired_difference

DEFAULT_PAIRS = 100
"""Paired episodes of one confirmation attempt."""
TEST = (
    "a fixed block of fresh paired episodes (seeds no decision of the search saw): confirmed when the plain 95 % "
    "interval's lower bound of the paired success difference is at least -margin; a failed answer moves to the next "
    "kept candidate with more mean calls, on a block of its own"
)


@dataclass(frozen=True)
class Attempt:
    """One confirmation attempt: ``mode`` beside the baseline on episodes [start, start + pairs)."""

    mode: str
    start: int
    pairs: int

    @property
    def episodes(self) -> range:
        return range(self.start, self.start + self.pairs)

    def jobs(self) -> list[tuple[str, int]]:
        """Baseline and candidate pair by pair, interleaved: a shared machine's drift hits both alike."""
        return [job for i in self.episodes for job in (("baseline", i), (self.mode, i))]


@dataclass
class Confirmation:
    """The confirmation as a state machine over the outcomes: ``next_attempt`` says what runs next.

    ``order``: the search's kept candidates to try, the answer first, then by mean calls upward.
    """

    order: list[str]
    first_episode: int
    pairs: int = DEFAULT_PAIRS
    margin: float = 0.05
    """As a fraction (0.05: five points)."""
    attempts: list[dict] = field(default_factory=list)
    answer: str | None = None
    """The confirmed mode ("baseline" when every kept candidate failed); None while attempts remain."""

    def __post_init__(self) -> None:
        if self.pairs < 2:
            raise ValueError(f"a confirmation needs at least 2 pairs, got {self.pairs}")
        if not 0 < self.margin < 1:
            raise ValueError(f"margin must be a fraction in (0, 1), got {self.margin}")

    def attempt(self, j: int) -> Attempt:
        return Attempt(self.order[j], self.first_episode + j * self.pairs, self.pairs)

    def advance(self, known: Mapping[tuple[str, int], bool]) -> Attempt | None:
        """Decide every attempt whose episodes are all in ``known`` ((mode, episode) -> success), in order; return
        the first one with episodes still to run, or None when the confirmation has its answer."""
        while self.answer is None:
            j = len(self.attempts)
            if j >= len(self.order):
                self.answer = "baseline"
                return None
            attempt = self.attempt(j)
            if any(job not in known for job in attempt.jobs()):
                return attempt
            ran = [known[(attempt.mode, i)] for i in attempt.episodes]
            base = [known[("baseline", i)] for i in attempt.episodes]
            diff = paired_difference(ran, base)
            confirmed = bool(diff["ci95"][0] >= -self.margin - 1e-12)
            self.attempts.append(
                {
                    "mode": attempt.mode,
                    "episodes": [attempt.start, attempt.start + attempt.pairs - 1],
                    "pairs": attempt.pairs,
                    "paired_difference": diff["mean"],
                    "ci95": [float(v) for v in diff["ci95"]],
                    "success_rate": sum(ran) / len(ran),
                    "baseline_success_rate": sum(base) / len(base),
                    "confirmed": confirmed,
                }
            )
            if confirmed:
                self.answer = attempt.mode
        return None


def fallback_order(answer: str, kept_calls: Mapping[str, float]) -> list[str]:
    """The candidates a confirmation tries: ``answer`` first, then every other kept one with more mean calls, fewest
    first (``kept_calls``: kept candidate -> its mean calls). The baseline answers need no confirmation: empty."""
    if answer == "baseline":
        return []
    own = kept_calls[answer]
    slower = sorted((calls, name) for name, calls in kept_calls.items() if name != answer and calls > own)
    return [answer, *(name for _, name in slower)]


def record(confirmation: Confirmation, seed: int) -> dict:
    """What schedule.json records of a finished confirmation (episode i ran on env seed ``seed + i``)."""
    attempts = [{**a, "seeds": [seed + a["episodes"][0], seed + a["episodes"][1]]} for a in confirmation.attempts]
    return {
        "confirmed": confirmation.answer is not None,
        "answer": confirmation.answer,
        "test": TEST,
        "pairs_per_attempt": confirmation.pairs,
        "margin_points": 100 * confirmation.margin,
        "attempts": attempts,
    }


__all__ = ["DEFAULT_PAIRS", "TEST", "Attempt", "Confirmation", "fallback_order", "record"]
