"""The sequential paired procedure of `fasa tune` on simulated problems whose answer is known.

Each problem gives every candidate a true success rate; the episodes of one seed share a latent
difficulty (so candidate and baseline outcomes are correlated, as paired episodes are), and each
mode adds its own noise. A candidate's true paired difference is its rate minus the baseline's,
exactly. The error the procedure controls: answering with a schedule whose true loss exceeds the
margin. The contract: at most 5 % of the runs, on every problem, stated in the assertion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from fasa.eval.stats import wilson_interval
from fasa.tuning.sequential import (
    ALPHA,
    Plan,
    Search,
    alpha_split,
    bisection_depths,
    bounds,
    decide,
    monotonicity,
    resume,
    run_search,
)

K = 16
MARGIN = 0.05
BASE = 0.52
NOISE = 0.25  # per-mode noise on the shared difficulty: up to 11 % discordant pairs at equal rates
ADAPTIVE_CALLS = 5.0


def outcomes(rates: dict[str, float], rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Paired outcomes with exactly the given success rates (baseline included).

    Episode i of every mode shares a difficulty z_i; a mode's own noise is correlated with the baseline's by
    N / K for static-N (a schedule near K acts almost as the baseline: fewer discordant pairs), 0 otherwise.
    """
    scale = math.sqrt(1 + NOISE**2)
    z = rng.standard_normal(n)
    own = rng.standard_normal(n)
    out = {}
    for mode, p in rates.items():
        rho = 1.0 if mode == "baseline" else int(mode[7:]) / K if mode.startswith("static-") else 0.0
        noise = rho * own + math.sqrt(1 - rho * rho) * rng.standard_normal(n)
        out[mode] = z + NOISE * noise < norm.ppf(p) * scale
    return out


def simulate(statics: dict[int, float], adaptive: dict[str, float], runs: int, seed: int, max_pairs: int = 200):
    """The procedure's answers over ``runs`` independent problems with these true rates."""
    rng = np.random.default_rng(seed)
    truth = {f"static-{n}": p - BASE for n, p in statics.items()} | {m: p - BASE for m, p in adaptive.items()}
    truth["baseline"] = 0.0
    plan = Plan(K, tuple(sorted(statics)), tuple(adaptive), margin=MARGIN, max_pairs=max_pairs, max_episodes=10**6)
    answers, episodes = [], []
    rates = {"baseline": BASE} | {f"static-{n}": p for n, p in statics.items()} | adaptive
    for _ in range(runs):
        data = outcomes(rates, rng, max_pairs)

        def outcome(mode: str, i: int, data: dict = data) -> tuple[bool, float, int]:
            calls = ADAPTIVE_CALLS if mode in adaptive else 0.0
            return bool(data[mode][i]), calls, 1

        search = run_search(plan, outcome)
        answers.append(search.answer())
        episodes.append(search.episodes)
    wrong = sum(truth[a] < -MARGIN for a in answers)
    return answers, wrong, float(np.mean(episodes)), truth


def knee() -> dict[int, float]:
    """Success rising with N to the baseline's, the shipped U-Net's shape (losses of 50, 30, 15, 4.5 points...)."""
    return {1: 0.01, 2: 0.02, 3: 0.21, 4: 0.37, 5: 0.475, 6: 0.495, 7: 0.505} | {n: BASE for n in range(8, K)}


def below_margin_plateau() -> dict[int, float]:
    """The hardest case for the error: every static N >= 4 loses a little more than the margin."""
    return {n: (0.1 if n < 4 else BASE - MARGIN - 0.005) for n in range(1, K)}


def non_monotone() -> dict[int, float]:
    """Success not monotone in N: the midpoint the bisection tests first is bad, faster ones are fine."""
    rates = {n: BASE for n in range(1, K)}
    rates.update({1: 0.05, 2: 0.1, 8: BASE - 0.15, 12: BASE - MARGIN - 0.005, 14: BASE - MARGIN - 0.005})
    return rates


def state(runs: int, wrong: int, what: str) -> str:
    lo, hi = wilson_interval(wrong, runs)
    return (
        f"{what}: {wrong} of {runs} runs picked a schedule losing more than the margin "
        f"({100 * wrong / runs:.1f} %, 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %); the contract is at most 5 %"
    )


@pytest.mark.parametrize(
    ("name", "statics", "adaptive", "runs", "seed"),
    [
        ("knee", knee(), {"fasa-plus-probe[min=4]": BASE - MARGIN - 0.01}, 400, 1),
        ("plateau just below the margin", below_margin_plateau(), {"fasa-plus": BASE - MARGIN - 0.005}, 800, 2),
        ("non-monotone", non_monotone(), {}, 400, 3),
    ],
)
def test_error_rate_at_most_five_percent(name, statics, adaptive, runs, seed):
    answers, wrong, _, _ = simulate(statics, adaptive, runs, seed=seed)
    message = state(runs, wrong, name)
    print(message)
    assert wrong / runs <= ALPHA, message


def naive_search(data: dict[str, np.ndarray], statics: list[int], max_pairs: int, block: int = 10) -> str:
    """What the procedure replaces: bisection keeping a candidate as soon as a plain 95 % interval's lower end
    is above -margin, looked at every ``block`` pairs, with no split of alpha (a normal interval, as the sweeps)."""
    lo, hi = 0, K
    while True:
        options = [n for n in statics if lo < n < hi]
        if not options:
            return "baseline" if hi == K else f"static-{hi}"
        n = min(options, key=lambda x: (abs(x - (lo + hi) / 2), x))
        d = data[f"static-{n}"].astype(float) - data["baseline"].astype(float)
        kept = False
        for m in range(block, max_pairs + 1, block):
            half = 1.96 * d[:m].std(ddof=1) / math.sqrt(m)
            if d[:m].mean() - half >= -MARGIN:
                kept = True
                break
        lo, hi = (lo, n) if kept else (n, hi)


def test_the_plateau_problem_catches_a_procedure_without_the_correction():
    """The plateau problem has teeth: repeated looks at a plain interval (no anytime validity, no split) pick a
    schedule losing more than the margin far more often than 5 %."""
    rng = np.random.default_rng(7)
    statics = below_margin_plateau()
    rates = {"baseline": BASE} | {f"static-{n}": p for n, p in statics.items()}
    runs = 300
    wrong = sum(naive_search(outcomes(rates, rng, 200), sorted(statics), 200) != "baseline" for _ in range(runs))
    assert wrong / runs > 2 * ALPHA, state(runs, wrong, "naive repeated looks")


def test_on_the_knee_the_answer_is_fast_and_cheaper_than_a_sweep():
    """Where statics from 8 on keep the baseline's success exactly, the answer is one of them in most runs, and
    the search spends under a third of the episodes of a sweep of 300 paired episodes per N (K x 300)."""
    answers, wrong, episodes, truth = simulate(knee(), {}, 200, seed=3, max_pairs=400)
    kept = [a for a in answers if a != "baseline"]
    assert len(kept) >= 0.8 * len(answers), f"only {len(kept)} of {len(answers)} runs found a kept schedule"
    assert all(truth[a] >= -MARGIN for a in kept)
    assert episodes < 300 * K / 3, f"{episodes:.0f} episodes on average"


def test_each_candidates_test_is_valid_under_every_look():
    """One candidate at exactly the margin, looked at every 10 pairs up to 1000: kept in at most alpha of the runs."""
    rng = np.random.default_rng(11)
    runs, n = 300, 1000
    kept = 0
    for _ in range(runs):
        data = outcomes({"baseline": BASE, "c": BASE - MARGIN}, rng, n)
        d = data["c"].astype(float) - data["baseline"].astype(float)
        kept += decide(d, MARGIN, ALPHA, range(10, n + 1, 10))[0] == "kept"
    assert kept / runs <= ALPHA, state(runs, kept, "one test at the margin")


def test_kept_is_exactly_a_lower_bound_at_or_above_minus_margin():
    rng = np.random.default_rng(5)
    for delta in (0.0, -0.02, -0.1):
        data = outcomes({"baseline": BASE, "c": BASE + delta}, rng, 400)
        d = data["c"].astype(float) - data["baseline"].astype(float)
        result = bounds(d, MARGIN, 0.01, range(10, 401, 10))
        assert result.lower <= result.mean <= result.upper
        assert (result.status == "kept") == (result.lower >= -MARGIN)
        assert (result.status == "dropped") == (result.upper <= -MARGIN)
    # all pairs equal: the bound rises above -margin after enough of them, and never above 0's neighbourhood
    tied = bounds(np.zeros(300), MARGIN, 0.01, range(10, 301, 10))
    assert tied.status == "kept" and -MARGIN <= tied.lower <= 0.0


def test_alpha_split_follows_the_bisection_tree():
    depths = bisection_depths(range(1, K), K)
    assert depths[8] == 0 and depths[4] == depths[12] == 1
    assert {depths[n] for n in (2, 6, 10, 14)} == {2} and {depths[n] for n in range(1, K, 2)} == {3}
    split = alpha_split(list(range(1, K)), ["fasa-plus"], K)
    assert math.isclose(sum(split.values()), ALPHA)
    assert split["static-8"] == split["fasa-plus"] == 2 * split["static-4"] == 8 * split["static-3"]


def test_monotonicity_check_flags_a_faster_schedule_that_wins():
    rng = np.random.default_rng(2)
    data = outcomes({"static-4": 0.7, "static-8": 0.3, "static-12": 0.7}, rng, 200)
    wins = {mode: dict(enumerate(map(bool, x))) for mode, x in data.items()}
    check = monotonicity(wins)
    assert not check["monotone"]
    assert {"faster": 4, "slower": 8} in [{k: v[k] for k in ("faster", "slower")} for v in check["violations"]]
    same = outcomes({"static-4": 0.3, "static-8": 0.5, "static-12": 0.7}, rng, 200)
    assert monotonicity({m: dict(enumerate(map(bool, x))) for m, x in same.items()})["monotone"]


def test_a_resumed_search_continues_where_it_stopped():
    """Outcomes of a run cut short, fed back, ask for exactly the episodes the uncut run ran next."""
    rng = np.random.default_rng(9)
    statics = knee()
    rates = {"baseline": BASE} | {f"static-{n}": p for n, p in statics.items()}
    data = outcomes(rates, rng, 300)
    plan = Plan(K, tuple(statics), (), margin=MARGIN, max_pairs=300, max_episodes=10**6)
    order: list[tuple[str, int]] = []

    def outcome(mode: str, i: int) -> tuple[bool, float, int]:
        order.append((mode, i))
        return bool(data[mode][i]), 0.0, 1

    full = run_search(plan, outcome)
    cut = len(order) // 2
    known = {job: (bool(data[job[0]][job[1]]), 0.0, 1) for job in order[:cut]}
    again = Search(plan)
    step = resume(again, known)
    assert step is not None
    missing = [job for job in step.jobs() if job not in known]
    assert missing[0] == order[cut]
    while step is not None:
        for job in step.jobs():
            if not again._has(*job):
                again.observe(*job, bool(data[job[0]][job[1]]), 0.0, 1)
        step = again.next_round()
    assert again.answer() == full.answer() and again.episodes == full.episodes


def test_the_episode_budget_ends_the_search_with_what_is_kept():
    rng = np.random.default_rng(4)
    data = outcomes({"baseline": BASE} | {f"static-{n}": p for n, p in knee().items()}, rng, 300)
    plan = Plan(K, tuple(range(1, K)), (), margin=MARGIN, max_pairs=300, max_episodes=120)
    search = run_search(plan, lambda m, i: (bool(data[m][i]), 0.0, 1))
    assert search.out_of_budget and search.episodes <= 120
    assert search.answer() == "baseline" or search.candidates[search.answer()].status == "kept"
