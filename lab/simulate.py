"""Simulated paired problems whose answer is known, for the search of `fasa tune` (numpy only).

Each problem gives every candidate a true success rate; the episodes of one seed share a latent difficulty
(so candidate and baseline outcomes are correlated, as paired episodes are), and each mode adds its own
noise, correlated with the baseline's by N / K for static-N (a schedule near K acts almost as the baseline).
A candidate's true paired difference is its rate minus the baseline's, exactly. The error the procedure
controls: answering with a schedule whose true loss exceeds the margin.

``python -m lab.simulate --out results/tune/simulation.json`` measures it on every problem
(tests/unit/test_tune_sequential.py asserts the same on fewer runs).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from statistics import NormalDist

import numpy as np

from fasa.stats import wilson_interval
from fasa.tuning.sequential import PROCEDURE_VERSION, Plan, run_search

K = 16
MARGIN = 0.05
BASE = 0.52
NOISE = 0.25  # per-mode noise on the shared difficulty: up to 11 % discordant pairs at equal rates
ADAPTIVE_CALLS = 5.0
HIGH_BASE = 0.9
LOW_KNEE_BASE = 0.95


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
        out[mode] = z + NOISE * noise < NormalDist().inv_cdf(p) * scale
    return out


def simulate(
    statics: dict[int, float],
    adaptive: dict[str, float],
    runs: int,
    seed: int,
    max_pairs: int = 200,
    base: float = BASE,
):
    """The procedure's answers over ``runs`` independent problems with these true rates (``base``: the baseline's)."""
    rng = np.random.default_rng(seed)
    truth = {f"static-{n}": p - base for n, p in statics.items()} | {m: p - base for m, p in adaptive.items()}
    truth["baseline"] = 0.0
    plan = Plan(K, tuple(sorted(statics)), tuple(adaptive), margin=MARGIN, max_pairs=max_pairs, max_episodes=10**6)
    answers, episodes = [], []
    rates = {"baseline": base} | {f"static-{n}": p for n, p in statics.items()} | adaptive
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
    """Success rising with N to the baseline's, the retired first-recipe U-Net's shape (losses of 50, 30, 15, 4.5
    points...)."""
    return {1: 0.01, 2: 0.02, 3: 0.21, 4: 0.37, 5: 0.475, 6: 0.495, 7: 0.505} | {n: BASE for n in range(8, K)}


def high_knee() -> dict[int, float]:
    """The same rise at a 90 % baseline (the retrained U-Nets' and the LeRobot policy's shape): fast N fail
    outright, N >= 8 are as good as K."""
    return {1: 0.001, 2: 0.01, 3: 0.08, 4: 0.46, 5: 0.76, 6: 0.82, 7: 0.87} | {n: HIGH_BASE for n in range(8, K)}


def low_knee() -> dict[int, float]:
    """Meta-World's shape: from N = 2 on as good as K at 95 %."""
    return {1: 0.3} | {n: LOW_KNEE_BASE for n in range(2, K)}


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


PROBLEMS = {
    "knee": (knee, {"fasa-plus-probe[min=4]": BASE - MARGIN - 0.01}, BASE),
    "knee at a 90 % baseline": (high_knee, {"fasa-plus-probe[min=4]": HIGH_BASE - MARGIN - 0.01}, HIGH_BASE),
    "low knee (N >= 2 as good as K)": (low_knee, {}, LOW_KNEE_BASE),
    "plateau just below the margin": (below_margin_plateau, {"fasa-plus": BASE - MARGIN - 0.005}, BASE),
    "non-monotone": (non_monotone, {}, BASE),
}
"""name -> (the static rates, the adaptive candidates' rates, the baseline's rate)."""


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/tune/simulation.json"))
    parser.add_argument("--runs", type=int, default=2000)
    args = parser.parse_args(argv)
    from fasa.io import write_json_atomic

    rows = {}
    for seed, (name, (statics, adaptive, base)) in enumerate(PROBLEMS.items()):
        answers, wrong, episodes, truth = simulate(
            statics(), adaptive, args.runs, seed=100 + seed, max_pairs=400, base=base
        )
        lo, hi = wilson_interval(wrong, args.runs)
        kept = sum(a != "baseline" for a in answers)
        calls = [K if a == "baseline" else ADAPTIVE_CALLS if a in adaptive else int(a[7:]) for a in answers]
        fastest = min(
            [n for n, p in statics().items() if p - base >= -MARGIN]
            + [ADAPTIVE_CALLS for p in adaptive.values() if p - base >= -MARGIN],
            default=K,
        )
        rows[name] = {
            "runs": args.runs,
            "baseline_rate": base,
            "wrong": wrong,
            "error_rate": wrong / args.runs,
            "error_ci95": [lo, hi],
            "found_a_faster_schedule": kept / args.runs,
            "mean_calls": float(np.mean(calls)),
            "fastest_truly_kept_calls": float(fastest),
            "mean_episodes": episodes,
        }
        print(f"{state(args.runs, wrong, name)}; mean calls {np.mean(calls):.2f}; mean episodes {episodes:.0f}")
    rng = np.random.default_rng(7)
    rates = {"baseline": BASE} | {f"static-{n}": p for n, p in below_margin_plateau().items()}
    naive_runs = args.runs // 4
    naive_wrong = sum(
        naive_search(outcomes(rates, rng, 400), sorted(below_margin_plateau()), 400) != "baseline"
        for _ in range(naive_runs)
    )
    result = {
        "command": f"python -m lab.simulate --out {args.out} --runs {args.runs}",
        "procedure_version": PROCEDURE_VERSION,
        "contract": "the rate of answering with a schedule whose true paired loss exceeds the margin is <= 5 %",
        "margin": MARGIN,
        "K": K,
        "max_pairs": 400,
        "problems": rows,
        "naive_repeated_looks_on_the_plateau": {
            "runs": naive_runs,
            "wrong": naive_wrong,
            "error_rate": naive_wrong / naive_runs,
            "what": "bisection keeping a candidate once a plain 95 % interval's lower end is >= -margin, looked at "
            "every 10 pairs, no split of alpha",
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
