"""How often `fasa tune`'s confirmation (fasa.tuning.confirmation) confirms an answer, by simulation with a known
truth: the chance that a fixed block of paired episodes passes the plain 95 % lower-bound test at a 5-point margin,
for answers that truly lose 0 to 8 points, at several shares of discordant pairs (pairs where exactly one of the two
episodes succeeds: what the paired test's spread comes from) and block sizes.

A truly equal answer that fails costs speed (the next kept candidate with more steps is confirmed instead); a truly
worse answer that passes costs success. The table shows both sides of that trade for the default block of 100
pairs and for larger ones (`--confirm-pairs`).

    python -m lab.confirmation_power --doc docs/tuning.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

OUT = Path("results/tune/confirmation_power.json")
BLOCK = "confirmation-power"
LOSSES = (0.0, 0.02, 0.05, 0.08)
DISCORDANT = (0.04, 0.08, 0.16)
PAIRS = (100, 200, 400)
MARGIN = 0.05


def confirm_rate(loss: float, discordant: float, pairs: int, runs: int, rng: np.random.Generator) -> float:
    """The share of ``runs`` blocks of ``pairs`` pairs whose paired difference passes the confirmation's test, for a
    candidate whose true difference is ``-loss`` with ``discordant`` of the pairs discordant."""
    from fasa.tuning.confirmation import Confirmation

    if loss > discordant:
        return float("nan")  # a loss larger than the discordant share cannot be made of discordant pairs
    p_worse = (discordant + loss) / 2  # candidate fails, baseline succeeds
    p_better = (discordant - loss) / 2  # candidate succeeds, baseline fails
    confirmed = 0
    for _ in range(runs):
        u = rng.random(pairs)
        candidate = np.where(u < p_worse, False, True)
        baseline = np.where((u >= p_worse) & (u < p_worse + p_better), False, True)
        known = {("baseline", i): bool(b) for i, b in enumerate(baseline)}
        known |= {("static-1", i): bool(c) for i, c in enumerate(candidate)}
        check = Confirmation(["static-1"], first_episode=0, pairs=pairs, margin=MARGIN)
        check.advance(known)
        confirmed += check.answer == "static-1"
    return confirmed / runs


def measure(runs: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rows = [
        {
            "loss_points": 100 * loss,
            "discordant": discordant,
            "pairs": pairs,
            "confirm_rate": confirm_rate(loss, discordant, pairs, runs, rng),
        }
        for loss in LOSSES
        for discordant in DISCORDANT
        for pairs in PAIRS
    ]
    return {
        "margin_points": 100 * MARGIN,
        "runs": runs,
        "seed": seed,
        "rows": rows,
        "command": f"python -m lab.confirmation_power --runs {runs} --doc docs/tuning.md",
    }


def table(result: dict) -> str:
    lines = [
        "| true loss | discordant pairs | " + " | ".join(f"{p} pairs" for p in PAIRS) + " |",
        "|---|---|" + "---|" * len(PAIRS),
    ]
    for loss in LOSSES:
        for discordant in DISCORDANT:
            cells = []
            for pairs in PAIRS:
                rate = next(
                    r["confirm_rate"]
                    for r in result["rows"]
                    if (r["loss_points"], r["discordant"], r["pairs"]) == (100 * loss, discordant, pairs)
                )
                cells.append("-" if rate != rate else f"{100 * rate:.0f} %")
            lines.append(f"| {100 * loss:.0f} points | {100 * discordant:.0f} % | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"The chance that the confirmation confirms an answer, {result['runs']} simulated blocks per cell (margin "
        f"{result['margin_points']:g} points; a true loss above the margin should fail, one below it should pass). "
        f"`{result['command']}` ([confirmation_power.json](../results/tune/confirmation_power.json)).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--doc", type=Path, default=None, help="a page with a 'fasa report confirmation-power' block")
    parser.add_argument("--table", action="store_true", help="only rewrite the block from the committed JSON")
    args = parser.parse_args(argv)
    import json

    from fasa.io import write_json_atomic
    from fasa.reporting.pages import check_block, write_block

    if args.doc is not None:
        check_block(args.doc, BLOCK)
    result = json.loads(OUT.read_text()) if args.table else measure(args.runs)
    if not args.table:
        write_json_atomic(OUT, result)
    print(table(result))
    if args.doc is not None:
        write_block(args.doc, table(result), OUT.parent, block=BLOCK)
    return result


if __name__ == "__main__":
    main()
