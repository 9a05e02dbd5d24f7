"""The sequential paired procedure of `fasa tune` on simulated problems whose answer is known
(lab.simulate: correlated paired Bernoulli outcomes with exact true rates). The error the procedure
controls: answering with a schedule whose true loss exceeds the margin. The contract: at most 5 % of the
runs, on every problem, stated in the assertion."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from fasa.tuning.sequential import (
    ALPHA,
    Plan,
    Search,
    alpha_split,
    antichain_weights,
    bisection_depths,
    bisection_tree,
    bounds,
    decide,
    heaviest_left_antichain,
    monotonicity,
    resume,
    run_search,
    tree_root,
)
from lab.simulate import (
    BASE,
    MARGIN,
    K,
    below_margin_plateau,
    knee,
    naive_search,
    non_monotone,
    outcomes,
    simulate,
    state,
)


@pytest.mark.parametrize(
    ("name", "statics", "adaptive", "runs", "seed"),
    [
        ("knee", knee(), {"fasa-plus-probe[min=4]": BASE - MARGIN - 0.01}, 400, 1),
        ("plateau just below the margin", below_margin_plateau(), {"fasa-plus": BASE - MARGIN - 0.005}, 800, 2),
        ("non-monotone", non_monotone(), {}, 400, 3),
    ],
)
@pytest.mark.slow
def test_error_rate_at_most_five_percent(name, statics, adaptive, runs, seed):
    answers, wrong, _, _ = simulate(statics, adaptive, runs, seed=seed)
    message = state(runs, wrong, name)
    print(message)
    assert wrong / runs <= ALPHA, message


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


def _left_ancestors(tree: dict) -> dict[int, set[int]]:
    """Each node's ancestors that hold it in their left subtree."""
    out: dict[int, set[int]] = {}

    def walk(node, above: frozenset) -> None:
        if node is None:
            return
        out[node] = set(above)
        left, right = tree[node]
        walk(left, above | {node})
        walk(right, above)

    walk(tree_root(tree), frozenset())
    return out


def _brute_heaviest_left_antichain(tree: dict, weights: dict) -> float:
    """Every subset of the nodes, kept where no member lies in another's left subtree."""
    above = _left_ancestors(tree)
    nodes = sorted(tree)
    best = 0.0
    for r in range(1, len(nodes) + 1):
        for subset in itertools.combinations(nodes, r):
            if all(not (above[n] & set(subset)) for n in subset):
                best = max(best, sum(weights[n] for n in subset))
    return best


def test_alpha_split_follows_the_bisection_tree():
    depths = bisection_depths(range(1, K), K)
    assert depths[8] == 0 and depths[4] == depths[12] == 1
    assert {depths[n] for n in (2, 6, 10, 14)} == {2} and {depths[n] for n in range(1, K, 2)} == {3}
    tree = bisection_tree(range(1, K), K)
    assert tree_root(tree) == 8 and tree[8] == (4, 12) and tree[4] == (2, 6) and tree[1] == (None, None)
    split = alpha_split(list(range(1, K)), ["fasa-plus"], K)
    # the union bound's terms: the heaviest set of statics that can hold the first wrong keep, and the adaptive one
    statics = {n: split[f"static-{n}"] for n in range(1, K)}
    assert math.isclose(heaviest_left_antichain(tree, statics) + split["fasa-plus"], ALPHA)
    assert math.isclose(_brute_heaviest_left_antichain(tree, statics) + split["fasa-plus"], ALPHA)
    assert split["static-8"] == split["fasa-plus"] == 2 * split["static-4"] == 4 * split["static-3"]
    assert split["static-3"] == split["static-2"]  # a node weighs as much as the heaviest set below its left
    # about twice the plain Bonferroni share of every node over the tree (weights 2^-depth over 4 levels and fasa-plus)
    assert split["static-8"] > 1.6 * ALPHA / 5 and split["static-3"] > 3 * ALPHA / 5 / 8


@pytest.mark.parametrize(
    ("steps", "base_steps"),
    [(range(1, 16), 16), (range(1, 5), 5), (range(1, 10), 10), ((1, 2, 3, 4, 5, 6, 8), 16), ((3, 5, 9, 10), 12)],
)
def test_every_left_antichain_weighs_at_most_one(steps, base_steps):
    tree = bisection_tree(steps, base_steps)
    weights = antichain_weights(steps, base_steps)
    assert sorted(weights) == sorted(steps)
    assert math.isclose(_brute_heaviest_left_antichain(tree, weights), 1.0)
    assert math.isclose(heaviest_left_antichain(tree, weights), 1.0)


def test_a_search_that_only_goes_left_is_a_fixed_sequence_at_the_whole_alpha():
    """Statics 2, 4, 8 of K = 16: each is tested only after the slower one was kept, so each gets all of alpha."""
    split = alpha_split([2, 4, 8], [], K)
    assert all(math.isclose(split[f"static-{n}"], ALPHA) for n in (2, 4, 8))


def test_the_search_walks_a_path_of_the_tree_it_splits_alpha_over():
    """The validity argument needs it: a node is tested after its parent, in the parent's left subtree only when the
    parent was kept, in its right subtree only when not."""
    rng = np.random.default_rng(8)
    tree = bisection_tree(range(1, K), K)
    for rates in (knee(), non_monotone(), below_margin_plateau()):
        data = outcomes({"baseline": BASE} | {f"static-{n}": p for n, p in rates.items()}, rng, 300)
        plan = Plan(K, tuple(rates), (), margin=MARGIN, max_pairs=300, max_episodes=10**6)
        order: list[str] = []

        def outcome(mode: str, i: int, data=data, order=order) -> tuple[bool, float, int]:
            if mode != "baseline" and mode not in order:
                order.append(mode)
            return bool(data[mode][i]), 0.0, 1

        search = run_search(plan, outcome)
        node = tree_root(tree)
        for mode in order:
            n = int(mode.removeprefix("static-"))
            assert n == node, f"tested {n} where the tree's path is at {node}"
            left, right = tree[n]
            node = left if search.candidates[mode].status == "kept" else right
        assert node is None  # the walk ended at a leaf's child: the bracket holds no more statics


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
