"""What a finished `fasa tune` search writes: schedule.json's and summary.json's contents (pure: the tests
rebuild them from the episodes), the answer's latency ratio, and the table `fasa tune` prints."""

from __future__ import annotations

from fasa.eval.tune_args import TuneArgs
from fasa.tuning.sequential import ALPHA, PROCEDURE_VERSION

PROCEDURE = (
    "anytime-valid bisection: per candidate a betting confidence sequence for the paired success difference "
    "(Waudby-Smith and Ramdas 2024; a nonnegative supermartingale, so Ville's inequality bounds the chance of "
    "ever keeping a candidate that loses more than the margin by its share of alpha, at any number of looks); "
    "bisection over N (kept: try fewer steps; else more), so the first wrong keep can only be a candidate none "
    "of whose kept ancestors lies above it in the tree, and two such never lie in one another's left subtree; "
    "alpha = 5 % is split before any episode so that every such set of statics (a left-antichain of the "
    "bisection tree) holds at most the statics' part, each adaptive candidate the root's share (weighted "
    "Bonferroni over the sets the first wrong keep can lie in), so P(answer loses more than the margin) <= 5 % "
    "whatever the search looks at and whether or not success is monotone in N; futility (not expected to be "
    "kept by the pair cap at an edge 1.5 standard errors above its estimate) and drops only steer the search; "
    "monotonicity is used only to choose what to test next and checked on the data afterwards"
)


def results(folder, args: TuneArgs, search, lines: list[dict], configs: dict, confirmation=None) -> tuple[dict, dict]:
    """schedule.json's and summary.json's contents from a finished search and its finished confirmation (a
    :class:`~fasa.tuning.confirmation.Confirmation`, or None when none ran) (pure: the tests rebuild them).

    The search's evidence and summary come from its own episodes (below --max-pairs); the confirmation's
    episodes (from --max-pairs on) are summarized apart, so a confirmed answer's search evidence reads as it did."""
    from fasa.eval.summary import summarize
    from fasa.schedule_file import FORMAT_VERSION, SCHEDULE_FILE, folder_sha256
    from fasa.tuning.confirmation import record
    from fasa.tuning.sequential import monotonicity

    every_line, lines = lines, [x for x in lines if x["episode"] < args.max_pairs]
    ran = [m for m in ("baseline", *args.candidates) if any(x["mode"] == m for x in lines)]
    summary = summarize(lines, {**folder.run, "modes": ran})
    answer = search.answer() if confirmation is None else confirmation.answer
    by_mode = summary["modes"]
    candidates = {}
    for name, c in search.candidates.items():
        if c.status is None:
            continue
        b = search.evidence(name)
        candidates[name] = {
            "status": c.note or c.status,
            "kept": c.status == "kept",
            "pairs": len(c.d),
            "alpha": c.alpha,
            "mean_calls": c.calls,
            "paired_difference": b.mean,
            "lower_bound": b.lower,
            "upper_bound": b.upper,
            "success_rate": by_mode[name]["success_rate"],
        }
    base_eps = by_mode["baseline"]["episodes"] if "baseline" in by_mode else 0
    latency_pairs, latency_note = 0, "the baseline itself"
    if answer == "baseline":
        pairs, diff, lower, upper = base_eps, 0.0, 0.0, 0.0
        calls, latency_ratio = float(args.base_steps), 1.0
    else:
        c, b = search.candidates[answer], search.evidence(answer)
        pairs, diff, lower, upper, calls = len(c.d), b.mean, b.lower, b.upper, float(c.calls)
        latency_ratio, latency_pairs, latency_note = latency(every_line, answer, by_mode[answer]["speedup"])
    wins = {m: {x["episode"]: bool(x["success"]) for x in lines if x["mode"] == m} for m in ran}
    base_on_pairs = [wins["baseline"][i] for i in range(pairs) if i in wins.get("baseline", {})]
    check = monotonicity({m: w for m, w in wins.items() if m.startswith("static-")})
    schedule = {
        "fasa_schedule": FORMAT_VERSION,
        "mode": answer,
        "config": configs[answer].to_dict() if answer in configs else _baseline_config(args.base_steps),
        "task": args.task,
        "sampler": args.sampler,
        "base_steps": args.base_steps,
        "policy": {
            "path": str(args.eval_args().policy_dir),
            "weights_sha256": folder_sha256(args.eval_args().policy_dir),
            "weights": folder.run.get("weights"),
        },
        "evidence": {
            "margin_points": args.margin,
            "paired_difference": diff,
            "lower_bound": lower,
            "upper_bound": upper,
            "bounds": f"always-valid; lower at the answer's share of alpha ({search.candidates[answer].alpha:.4g}) "
            "of the family's 5 %, upper at 5 %"
            if answer != "baseline"
            else "the baseline itself",
            "plain_ci95": by_mode[answer]["success_diff_vs_baseline"]["ci95"] if answer != "baseline" else [0.0, 0.0],
            "pairs": pairs,
            "seeds": [args.seed, args.seed + pairs - 1],
            "success_rate": by_mode[answer]["success_rate"],
            "baseline_success_rate": sum(base_on_pairs) / len(base_on_pairs) if base_on_pairs else None,
            "mean_calls": calls,
            "step_ratio": args.base_steps / calls,
            "latency_ratio": latency_ratio,
            "latency_pairs": latency_pairs,
            "latency_note": latency_note,
            "episodes_spent": len(every_line),
        },
        "search": {
            "procedure": PROCEDURE,
            "procedure_version": PROCEDURE_VERSION,
            "alpha": ALPHA,
            "block": args.block,
            "max_pairs": args.max_pairs,
            "max_episodes": args.max_episodes,
            "out_of_budget": search.out_of_budget,
            "bracket": [search.lo, search.hi],
            "candidates_declared": list(args.candidates),
        },
        "candidates": candidates,
        "monotonicity": {
            **check,
            "note": "paired differences between every two static schedules run, on their common episodes; a "
            "violation is a faster one whose plain 95 % interval lies above the slower one's",
        },
        "command": args.command(),
    }
    if confirmation is not None:
        schedule["confirmation"] = record(confirmation, args.seed)
        summary["confirmation"] = schedule["confirmation"]
    summary["tune"] = {"schedule": SCHEDULE_FILE, "answer": answer, "episodes": len(every_line)}
    return schedule, summary


def latency(lines: list[dict], answer: str, overall: float) -> tuple[float, int, str]:
    """The baseline's mean request latency over the answer's, on the pairs whose two episodes ran in the same
    rounds (interleaved, as `fasa eval` runs modes, so that a shared machine's drift hits both alike). The search
    runs its candidates one after another; where no pair ran together, the ratio over all episodes, said so."""
    import numpy as np

    where = {(x["mode"], x["episode"]): k for k, x in enumerate(lines)}
    own = [k for (mode, _), k in where.items() if mode == answer]
    first, last = min(own), max(own)
    together = sorted(
        i for (mode, i), k in where.items() if mode == "baseline" and first <= k <= last and (answer, i) in where
    )
    if not together:
        return overall, 0, "over all episodes of both (they ran at different times: a shared machine's drift enters)"

    def mean_latency(mode: str) -> float:
        return float(np.mean([v for i in together for v in lines[where[(mode, i)]]["latency_ms"]]))

    ratio = mean_latency("baseline") / mean_latency(answer)
    return ratio, len(together), "on the pairs whose baseline and answer episodes ran in the same rounds"


def _baseline_config(base_steps: int) -> dict:
    from fasa.modes import mode_config

    return mode_config("baseline", base_steps, None).to_dict()


def format_schedule(schedule: dict) -> str:
    """What `fasa tune` prints at the end."""
    e = schedule["evidence"]
    rows = [
        f"{schedule['task']}  {schedule['sampler']} K={schedule['base_steps']}  margin {e['margin_points']:g} points",
        f"{'candidate':<28}{'status':<46}{'pairs':>6}{'calls':>7}{'diff':>8}{'lower':>8}",
    ]
    for name, c in schedule["candidates"].items():
        calls = f"{c['mean_calls']:.1f}" if c["mean_calls"] is not None else "-"
        rows.append(
            f"{name:<28}{c['status'][:45]:<46}{c['pairs']:>6}{calls:>7}{100 * c['paired_difference']:>+8.1f}"
            f"{100 * c['lower_bound']:>+8.1f}"
        )
    rows.append(
        f"chosen: {schedule['mode']} ({e['mean_calls']:.1f} calls, step ratio {e['step_ratio']:.2f}x, latency ratio "
        f"{e['latency_ratio']:.2f}x), paired difference {100 * e['paired_difference']:+.1f} points, lower bound "
        f"{100 * e['lower_bound']:+.1f}, over {e['pairs']} pairs; {e['episodes_spent']} episodes in all"
    )
    rows += confirmation_lines(schedule)
    return "\n".join(rows)


def confirmation_lines(schedule: dict) -> list[str]:
    """The confirmation's attempts, one line each, and whether the schedule is confirmed."""
    confirmation = schedule.get("confirmation")
    if confirmation is None:
        return ["not confirmed: no confirmation ran (--confirm-pairs 0, or a search from before tunes confirmed)"]
    rows = []
    for a in confirmation["attempts"]:
        lo, hi = a["ci95"]
        verdict = "confirmed" if a["confirmed"] else "not confirmed"
        rows.append(
            f"confirmation of {a['mode']} on seeds {a['seeds'][0]}-{a['seeds'][1]}: {100 * a['success_rate']:.0f} % "
            f"against {100 * a['baseline_success_rate']:.0f} %, {100 * a['paired_difference']:+.1f} "
            f"[{100 * lo:+.1f}, {100 * hi:+.1f}] points: {verdict}"
        )
    if confirmation["answer"] == "baseline" and confirmation["attempts"]:
        rows.append("no kept candidate was confirmed: the answer is the baseline")
    return rows


__all__ = ["PROCEDURE", "confirmation_lines", "format_schedule", "latency", "results"]
