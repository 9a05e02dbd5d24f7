"""Every committed `fasa tune` run beside the committed sweep of the same policy, sampler and K.

For each ``results/tune/*/schedule.json`` (the shipped policies) and ``legacy/results/tune/*/schedule.json``
(policies since replaced: the first-recipe PickCube and PushCube U-Nets, the first-recipe PickCube flow policy): the
schedule tune chose, its evidence (paired difference, always-valid lower bound, pairs, seeds, step and latency
ratios), the episodes it spent and the version of the search that spent them; beside it the sweeps of the same
(task, policy, sampler, K), from the same side (a legacy tune run beside the legacy sweeps, a shipped one beside the
others; and never a sweep whose run.json names other weights), the one with the longest static curve: the sweep's
own answer (its fastest static N whose fixed-n paired 95 % interval clears -margin, no correction for its many
comparisons), the N it tested, and its cost: the episodes of its modes that tune's candidates cover
(:func:`lab.replay.covered_episodes`; all its modes' episodes are given beside). Other sweeps of the same
policy, a probe sweep say, are listed but not counted. Agreement: "same", "slower (safer)" when tune's schedule
takes more calls than the sweep's, "faster" when fewer. A tune candidate the sweep never ran (tune tests every N in
1..K-1, a sweep a grid) can make tune's answer faster than the sweep could say.

    python -m lab.tuned --out results/tune/measured.json --doc docs/tuning.md --readme README.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fasa.results_io import RUN_FILE, recorded_engine
from lab.replay import DEFAULT_ROOTS, covered_episodes, sweep_answer, sweep_folders

TUNE_ROOT = Path("results/tune")
LEGACY_TUNE_ROOT = Path("legacy/results/tune")
"""Tune runs of policies since replaced (their sweeps are under legacy/results/ too)."""
VALIDATION = "validation"
"""``fasa eval --schedule`` runs of a tuned schedule on seeds the search never saw (eval's, from 1000, for a search
on tune's own seeds from 5000; from 5000 for the searches that ran from 1000): ROOT/validation/NAME for the tune
folder ROOT/NAME."""
BLOCK = "tune"
"""The docs page's generated block: ``<!-- fasa report tune: begin -->`` ... ``end -->``."""


def _calls(summary: dict, mode: str) -> float:
    return float(summary["base_steps"]) if mode == "baseline" else float(summary["modes"][mode]["mean_steps"])


def _policy_key(path: str) -> str:
    return Path(path).as_posix().rstrip("/")


def _statics(summary: dict) -> list[int]:
    k = summary["base_steps"]
    return sorted(
        int(m[7:]) for m in summary["modes"] if m.startswith("static-") and m[7:].isdigit() and int(m[7:]) < k
    )


def _legacy(path: Path | str) -> bool:
    return Path(path).parts[:1] == ("legacy",)


def validation(tune_folder: Path) -> dict | None:
    """The tuned schedule's paired difference to the baseline on unseen seeds, where such a run is committed."""
    path = tune_folder.parent / VALIDATION / tune_folder.name / "summary.json"
    if not path.is_file():
        return None
    summary = json.loads(path.read_text())
    mode = next((m for m in summary["modes"] if m.startswith("schedule:")), None)
    if mode is None:
        return None
    diff = summary["modes"][mode]["success_diff_vs_baseline"]
    return {
        "folder": str(path.parent),
        "seeds": [summary["seed"], summary["seed"] + summary["episodes"] - 1],
        "pairs": diff["pairs"],
        "success_rate": summary["modes"][mode]["success_rate"],
        "baseline_success_rate": summary["modes"]["baseline"]["success_rate"],
        "paired_difference": diff["mean"],
        "ci95": diff["ci95"],
        "kept": diff["ci95"][0] >= -0.05,
    }


def row(schedule_path: Path, sweeps: list[Path]) -> dict:
    """One tune run and the sweeps of its (task, policy, sampler, K)."""
    schedule = json.loads(schedule_path.read_text())
    evidence = schedule["evidence"]
    task, sampler, k = schedule["task"], schedule["sampler"], schedule["base_steps"]
    policy = _policy_key(schedule["policy"]["path"])
    tune_run = json.loads((schedule_path.parent / RUN_FILE).read_text())
    matching = []
    for folder in sweeps:
        if _legacy(folder) != _legacy(schedule_path):
            continue  # a replaced policy's runs are compared with each other only
        summary = json.loads((folder / "summary.json").read_text())
        weights = json.loads((folder / RUN_FILE).read_text()).get("weights")
        if weights and tune_run.get("weights") and weights != tune_run["weights"]:
            continue  # the same path, other weights
        if (summary["task"], _policy_key(summary["policy"]), summary["sampler"], summary["base_steps"]) == (
            task,
            policy,
            sampler,
            k,
        ):
            matching.append((folder, summary))
    entry = {
        "folder": str(schedule_path.parent),
        "task": task,
        "policy": policy,
        "sampler": sampler,
        "base_steps": k,
        "legacy": _legacy(schedule_path),
        "procedure_version": schedule["search"].get("procedure_version", 1),
        "engine": recorded_engine(tune_run),
        "answer": schedule["mode"],
        "mean_calls": evidence["mean_calls"],
        "step_ratio": evidence["step_ratio"],
        "latency_ratio": evidence.get("latency_ratio"),
        "paired_difference": evidence["paired_difference"],
        "lower_bound": evidence["lower_bound"],
        "pairs": evidence["pairs"],
        "seeds": evidence["seeds"],
        "success_rate": evidence["success_rate"],
        "baseline_success_rate": evidence["baseline_success_rate"],
        "episodes": evidence["episodes_spent"],
        "command": schedule.get("command"),
        "candidates": {
            name: {
                key: c.get(key) for key in ("status", "kept", "pairs", "mean_calls", "paired_difference", "lower_bound")
            }
            for name, c in schedule.get("candidates", {}).items()
        },
        "monotone": schedule.get("monotonicity", {}).get("monotone"),
        "monotonicity_pairs": schedule.get("monotonicity", {}).get("pairs_checked"),
        "sweeps": [str(folder) for folder, _ in matching],
        "validation": validation(schedule_path.parent),
        "confirmation": schedule.get("confirmation"),
    }
    if not matching:
        return {**entry, "sweep_answer": None, "agreement": "no sweep"}
    # the sweep with the longest static curve answers, and its episodes are the sweep's cost
    curves = [(f, s) for f, s in matching if len(_statics(s)) >= 2] or matching
    folder, summary = max(curves, key=lambda fs: len(_statics(fs[1])))
    answer = sweep_answer(summary)
    tune_calls, sweep_calls = entry["mean_calls"], _calls(summary, answer)
    agreement = "same" if answer == entry["answer"] else "slower (safer)" if tune_calls > sweep_calls else "faster"
    cost = covered_episodes(folder)  # what finding the sweep's answer cost, in the modes tune also tests
    return {
        **entry,
        "sweep": str(folder),
        "sweep_statics": _statics(summary),
        "sweep_pairs": summary["episodes"],
        "sweep_answer": answer,
        "sweep_covered_modes": cost["covered_modes"],
        "sweep_episodes": cost["covered"],
        "sweep_episodes_all_modes": cost["all_modes"],
        "episodes_ratio": entry["episodes"] / cost["covered"],
        "episodes_ratio_all_modes": entry["episodes"] / cost["all_modes"],
        "agreement": agreement,
    }


def _mean(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None]
    return sum(values) / len(values) if values else None


def measure(roots: tuple[Path, ...] = (TUNE_ROOT, LEGACY_TUNE_ROOT), sweep_roots: tuple[str, ...] = DEFAULT_ROOTS):
    sweeps = sweep_folders(sweep_roots)
    rows = [row(path, sweeps) for root in roots for path in sorted(Path(root).glob("*/schedule.json"))]
    return {
        "command": "python -m lab.tuned --out results/tune/measured.json --doc docs/tuning.md --readme README.md",
        "note": "each committed fasa tune run beside the committed sweep(s) of the same task, policy, sampler and K; "
        "the sweep's answer is its fastest static N whose fixed-n paired 95 % interval clears -5 points; its cost is "
        "its episodes in the modes tune's candidates cover (baseline, static N < K, tune's default adaptive one)",
        "runs": len(rows),
        "agreement": {
            k: sum(r["agreement"] == k for r in rows) for k in ("same", "slower (safer)", "faster", "no sweep")
        },
        "mean_episodes_ratio": _mean(rows, "episodes_ratio"),
        "mean_episodes_ratio_all_modes": _mean(rows, "episodes_ratio_all_modes"),
        "by_procedure_version": {
            str(v): _mean([r for r in rows if r["procedure_version"] == v], "episodes_ratio")
            for v in sorted({r["procedure_version"] for r in rows})
        },
        # a short sweep cannot confirm a 5-point margin at all (results/tune/README.md says why), so the ratio
        # against it measures how soon tune stops, not what a confirmed answer costs: reported apart
        "by_sweep_pairs": {
            str(n): _mean([r for r in rows if r.get("sweep_pairs") == n], "episodes_ratio")
            for n in sorted({r["sweep_pairs"] for r in rows if r.get("sweep_pairs")}, reverse=True)
        },
        "target_mean_episodes_ratio": 1 / 3,
        "rows": rows,
    }


def policy_kind(policy: str) -> str:
    """ "DiT", "flow" or "U-Net": the class a shipped checkpoint's name says (TASK-dit, TASK-flow, or a U-Net)."""
    name = Path(policy).name
    return "DiT" if name.endswith("-dit") else "flow" if name.endswith("-flow") else "U-Net"


def _label(r: dict) -> str:
    where = r["task"] if Path(r["policy"]).name != "MT10" else f"{r['task']} (MT10)"
    return f"{where} {policy_kind(r['policy'])}" + (" (first recipe, legacy)" if r.get("legacy") else "")


def table(result: dict) -> str:
    lines = [
        "| policy | sampler, K | tune's schedule | step ratio | success (baseline), pairs | paired difference "
        "[always-valid lower bound] | episodes (search) | sweep's schedule (N tested) | sweep's episodes: covered "
        "(all modes) | ratio | agreement |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        if r.get("sweep_answer"):  # the sweep's answer, the N it tested, its cost and tune's share of it
            statics = ", ".join(map(str, r["sweep_statics"]))
            sweep = f"{r['sweep_answer']} (N {statics}; {r['sweep_pairs']} pairs) "
            sweep += f"| {r['sweep_episodes']:,} ({r['sweep_episodes_all_modes']:,}) | {r['episodes_ratio']:.2f}"
        else:
            sweep = "none | - | -"
        lines.append(
            f"| {_label(r)} | {r['sampler']}-{r['base_steps']} | **{r['answer']}** | {r['step_ratio']:.2f}x "
            f"| {100 * r['success_rate']:.1f} % ({100 * r['baseline_success_rate']:.1f} %), {r['pairs']} "
            f"| {100 * r['paired_difference']:+.1f} [{100 * r['lower_bound']:+.1f}] "
            f"| {r['episodes']:,} (v{r['procedure_version']}) | {sweep} | {r['agreement']} |"
        )
    lines.append("")
    for r in result["rows"]:
        path = "; ".join(
            f"{name} {c['status'].split(':')[0]} at {c['pairs']} pairs ({100 * c['paired_difference']:+.1f} "
            f"[{100 * c['lower_bound']:+.1f}], {c['mean_calls']:.1f} calls)"
            for name, c in sorted(r["candidates"].items(), key=lambda nc: nc[1]["mean_calls"])
            if c["pairs"]
        )
        check = "monotone" if r["monotone"] else "**not monotone**"
        unseen = ""
        if r.get("confirmation") is not None:
            unseen = f" Confirmation: {_checked(r)}."
        elif r.get("validation"):
            unseen = f" On unseen seeds {r['validation']['seeds'][0]}-{r['validation']['seeds'][1]}: {_checked(r)}."
        # a retired policy's command names the path it had then, which now holds other weights
        then = f" (run when it was `{r['policy']}`; it is now `legacy/{r['policy']}`)" if r.get("legacy") else ""
        lines.append(
            f"- **{_label(r)}, {r['sampler']}-{r['base_steps']}**, seeds {r['seeds'][0]}-{r['seeds'][1]}, "
            f"engine {r['engine']}: {path}. Success {check} in N over {r['monotonicity_pairs']} pairs of "
            f"statics.{unseen} `{r['command']}`{then}"
        )
    ratio, all_modes = result["mean_episodes_ratio"], result["mean_episodes_ratio_all_modes"]
    agreement = ", ".join(f"{n} {k}" for k, n in result["agreement"].items() if n)
    versions = ", ".join(
        f"v{v}: {mean:.2f}" for v, mean in result.get("by_procedure_version", {}).items() if mean is not None
    )
    by_pairs = ", ".join(
        f"{n} pairs per mode: {mean:.2f}" for n, mean in result.get("by_sweep_pairs", {}).items() if mean is not None
    )
    lines += [
        "",
        f"{result['runs']} tuned policies: {agreement}. Mean episodes against the sweep's covered ones: "
        + (f"{ratio:.2f} (target at most 0.33; against all the sweep's modes {all_modes:.2f})" if ratio else "-")
        + (f"; by the search's version, {versions}" if versions else "")
        + (f"; by the sweep's pairs per mode, {by_pairs}." if by_pairs else ".")
        + " Generated by `python -m lab.tuned` from `results/tune/*/schedule.json`, "
        "`legacy/results/tune/*/schedule.json` and the sweeps' folders "
        "([measured.json](../results/tune/measured.json)).",
    ]
    return "\n".join(lines)


def _confirmed(confirmation: dict) -> str:
    """The confirmation's last attempt (the confirmed one, or the last that failed), and the answers it moved from."""
    attempts = confirmation["attempts"]
    if not attempts:
        return "the baseline itself"
    last = attempts[-1]
    low, high = (100 * x for x in last["ci95"])
    moved = [a["mode"] for a in attempts if not a["confirmed"]]
    verdict = "**confirmed**" if last["confirmed"] else "**not confirmed**: the answer is the baseline"
    since = f" ({', '.join(moved)} failed it)" if moved and last["confirmed"] else ""
    return (
        f"{100 * last['paired_difference']:+.1f} [{low:+.1f}, {high:+.1f}] on {last['pairs']} pairs, seeds "
        f"{last['seeds'][0]}-{last['seeds'][1]}: {verdict}{since}"
    )


def _checked(r: dict) -> str:
    if r.get("confirmation") is not None:
        return _confirmed(r["confirmation"])
    v = r.get("validation")
    if v is None:
        return "not yet"
    low, high = (100 * x for x in v["ci95"])
    # kept as fasa eval means it; below the margin with the whole interval; else these pairs cannot tell
    verdict = "kept" if v["kept"] else "**loses more than 5 points**" if high < -5 else "**not confirmed**"
    return f"{100 * v['paired_difference']:+.1f} [{low:+.1f}, {high:+.1f}] on {v['pairs']} pairs: {verdict}"


def brief(result: dict) -> str:
    """The README's table: per tuned policy, the schedule to deploy and what it was measured to keep."""
    lines = [
        "| policy | fixed K | tuned schedule | step ratio | success, tuned (fixed K) | paired difference "
        "[always-valid lower bound] | pairs | episodes spent | confirmed on fresh seeds: difference [95 % CI] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        if r.get("legacy"):
            continue  # the README lists what a user deploys: the shipped policies
        lines.append(
            f"| {_label(r)} | {r['sampler']}-{r['base_steps']} | **{r['answer']}** | {r['step_ratio']:.2f}x "
            f"| {100 * r['success_rate']:.1f} % ({100 * r['baseline_success_rate']:.1f} %) "
            f"| {100 * r['paired_difference']:+.1f} [{100 * r['lower_bound']:+.1f}] points | {r['pairs']} "
            f"| {r['episodes']:,} | {_checked(r)} |"
        )
    lines += [
        "",
        "From `results/tune/*/schedule.json` (`python -m lab.tuned --readme README.md`); each beside the "
        "committed sweep of the same policy in [tune and calibrate](docs/tuning.md).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=TUNE_ROOT / "measured.json")
    parser.add_argument("--doc", type=Path, default=None, help="a docs page with a 'fasa report tune' block to fill")
    parser.add_argument("--readme", type=Path, default=None, help="a README with a 'fasa report tune' block (brief)")
    args = parser.parse_args(argv)
    from fasa.io import write_json_atomic
    from fasa.reporting.pages import check_block, write_block

    for page in (args.doc, args.readme):
        if page is not None:
            check_block(page, BLOCK)
    result = measure()
    write_json_atomic(args.out, result)
    print(table(result))
    if args.doc is not None:
        write_block(args.doc, table(result), args.out.parent, block=BLOCK)
    if args.readme is not None:
        write_block(args.readme, brief(result), args.out.parent, block=BLOCK)
    return result


if __name__ == "__main__":
    main()
