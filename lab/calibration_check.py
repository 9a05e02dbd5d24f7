"""`fasa calibrate` held against the simulator: its recommendation beside the committed static curves.

For each (policy, sampler, K) with a committed static curve and recorded episodes to calibrate on, the
simulator's answer is the curve's fastest kept static N (the contract's "kept": the fixed-n paired 95 %
interval's lower end >= -5 points; none kept: above the largest N the curve tested). Calibrate's answer at a
tolerance tau is the fewest static N whose open-loop deviation statistic is at most tau (K where none is).
Three statistics are tried, each relative to the policy's own sampling spread (noise_spread): the mean
deviation (calibrate's), its bootstrap upper 95 % end, and the 95th percentile (the requests where it matters
most). The tolerance is chosen on the fit split (the largest tau whose answer is never faster than the
simulator's there) and reported on the held-out split: how often calibrate's N is at or above the
simulator's (safe), and within 2x of it in steps. The split is fixed here, by task: PickCube fits,
PushCube and StackCube are held out.

``python -m lab.calibration_check --run`` measures the calibrations it lacks (fasa calibrate, minutes
each on a CPU) and writes results/calibrate/validation.json; without --run it only reads what is committed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

LEGACY = "legacy/"
"""Where the first-recipe state U-Nets and everything that measured them went (legacy/README.md)."""
CASES = [
    # (the calibration folder, the sweep with the static curve, policy, sampler, K). The DDIM U-Net ones are
    # `fasa sweep experiments/calibrate.toml` runs; the first-recipe U-Nets' (candidates up to 8, calibrate's default
    # then; now every N below K) are kept as cases under legacy/ (weights, calibrations and sweeps together).
    (
        f"{LEGACY}results/calibrate/PickCube-v1-ddim-16",
        f"{LEGACY}results/knee/PickCube-v1-ddim-16",
        f"{LEGACY}checkpoints/PickCube-v1",
        "ddim",
        16,
    ),
    (
        f"{LEGACY}results/calibrate/PushCube-v1-ddim-16",
        f"{LEGACY}results/knee/PushCube-v1-ddim-16",
        f"{LEGACY}checkpoints/PushCube-v1",
        "ddim",
        16,
    ),
    (
        f"{LEGACY}results/calibrate/StackCube-v1-ddim-16",
        f"{LEGACY}results/knee/StackCube-v1-ddim-16",
        f"{LEGACY}checkpoints/StackCube-v1",
        "ddim",
        16,
    ),
    (
        f"{LEGACY}results/calibrate/PickCube-v1-dit-dpm-5",
        f"{LEGACY}results/eval/PickCube-v1-dit-dpm-5",
        f"{LEGACY}checkpoints/PickCube-v1-dit",
        "dpm",
        5,
    ),
    (
        f"{LEGACY}results/calibrate/PushCube-v1-dit-dpm-5",
        f"{LEGACY}results/eval/PushCube-v1-dit-dpm-5",
        f"{LEGACY}checkpoints/PushCube-v1-dit",
        "dpm",
        5,
    ),
    (
        f"{LEGACY}results/calibrate/PickCube-v1-dit-dpm-10",
        f"{LEGACY}results/eval/PickCube-v1-dit-dpm-10",
        f"{LEGACY}checkpoints/PickCube-v1-dit",
        "dpm",
        10,
    ),
    (
        f"{LEGACY}results/calibrate/PushCube-v1-dit-dpm-10",
        f"{LEGACY}results/eval/PushCube-v1-dit-dpm-10",
        f"{LEGACY}checkpoints/PushCube-v1-dit",
        "dpm",
        10,
    ),
    (
        f"{LEGACY}results/calibrate/PickCube-v1-flow-euler-10",
        f"{LEGACY}results/eval/PickCube-v1-flow-euler-10",
        f"{LEGACY}checkpoints/PickCube-v1-flow",
        "euler",
        10,
    ),
    (
        f"{LEGACY}results/calibrate/PushCube-v1-flow-euler-10",
        f"{LEGACY}results/eval/PushCube-v1-flow-euler-10",
        f"{LEGACY}checkpoints/PushCube-v1-flow",
        "euler",
        10,
    ),
    (
        f"{LEGACY}results/calibrate/PickCube-v1-dpm-16",
        f"{LEGACY}results/knee/PickCube-v1-dpm-16",
        f"{LEGACY}checkpoints/PickCube-v1",
        "dpm",
        16,
    ),
    (
        f"{LEGACY}results/calibrate/PushCube-v1-dpm-16",
        f"{LEGACY}results/knee/PushCube-v1-dpm-16",
        f"{LEGACY}checkpoints/PushCube-v1",
        "dpm",
        16,
    ),
    # the retrained U-Nets, once their knee (experiments/knee.toml) is committed: `--run` calibrates them then
    (
        "results/calibrate/PickCube-v1-ddim-16",
        "results/knee/PickCube-v1-ddim-16",
        "checkpoints/PickCube-v1",
        "ddim",
        16,
    ),
    (
        "results/calibrate/PushCube-v1-ddim-16",
        "results/knee/PushCube-v1-ddim-16",
        "checkpoints/PushCube-v1",
        "ddim",
        16,
    ),
    (
        "results/calibrate/StackCube-v1-ddim-16",
        "results/knee/StackCube-v1-ddim-16",
        "checkpoints/StackCube-v1",
        "ddim",
        16,
    ),
    # the U-Nets that shipped before a stronger retraining replaced them (scripts/retire.py --back-to): their
    # calibration and knee moved beside their other results. First the 100-demonstration PickCube U-Net, replaced
    # by the 300-demonstration one
    (
        "results/recipe/retrain/PickCube-v1-calibrate-ddim-16",
        "results/recipe/retrain/PickCube-v1-knee-ddim-16",
        "checkpoints/retrain/PickCube-v1",
        "ddim",
        16,
    ),
    # the 300-demonstration StackCube U-Net (10,000 iterations) that shipped before the 25,000-iteration one
    (
        "results/recipe/retrain-300/StackCube-v1-calibrate-ddim-16",
        "results/recipe/retrain-300/StackCube-v1-knee-ddim-16",
        "checkpoints/retrain-300/StackCube-v1",
        "ddim",
        16,
    ),
    # the retrained DiTs and flow policies at their own sampler and K, on their 100-pair curves
    # (experiments/classes.toml)
    (
        "results/calibrate/PickCube-v1-dit-dpm-5",
        "results/eval/PickCube-v1-dit-dpm-5",
        "checkpoints/PickCube-v1-dit",
        "dpm",
        5,
    ),
    (
        "results/calibrate/PushCube-v1-dit-dpm-5",
        "results/eval/PushCube-v1-dit-dpm-5",
        "checkpoints/PushCube-v1-dit",
        "dpm",
        5,
    ),
    (
        "results/calibrate/PickCube-v1-flow-euler-10",
        "results/eval/PickCube-v1-flow-euler-10",
        "checkpoints/PickCube-v1-flow",
        "euler",
        10,
    ),
    (
        "results/calibrate/PushCube-v1-flow-euler-10",
        "results/eval/PushCube-v1-flow-euler-10",
        "checkpoints/PushCube-v1-flow",
        "euler",
        10,
    ),
]
FIT_TASKS = ("PickCube-v1",)
"""The fit split; every other task's cases are held out."""
MARGIN = 0.05
STATISTICS = {
    "mean": "mean deviation / noise_spread (calibrate's criterion)",
    "mean_upper95": "the bootstrap upper 95 % end of mean deviation / noise_spread (episodes resampled)",
    "p95": "95th percentile of the per-request deviation / noise_spread (the requests where it matters most)",
}
TAUS = [round(0.05 * i, 2) for i in range(1, 41)]
ROOT = Path("results/calibrate")
EPISODES = 5


def case_name(folder: str) -> str:
    """A case's name: its calibration folder's (TASK-[CLASS-]SAMPLER-K)."""
    return Path(folder).name


def task_of(name: str) -> str:
    return name.split("-v1")[0] + "-v1"


def calibrate_command(folder: str, policy: str, sampler: str, k: int) -> list[str]:
    """The `fasa calibrate` run of one case: every static N in 1..K-1, on the task's recorded demonstrations."""
    task = task_of(case_name(folder))
    candidates = [f"static-{n}" for n in range(1, k)]
    return [
        "fasa", "calibrate", "--task", task, "--policy", policy, "--demos", f"data/demos/{task}",
        "--sampler", sampler, "--base-steps", str(k), "--episodes", str(EPISODES),
        "--candidates", *candidates, "--out", folder,
    ]  # fmt: skip


def simulator_answer(sweep: Path) -> tuple[int | None, int]:
    """The sweep's fastest kept static N (None: none of its statics kept) and the largest N it tested."""
    summary = json.loads((sweep / "summary.json").read_text())
    statics = {int(m[7:]): e for m, e in summary["modes"].items() if m.startswith("static-") and m[7:].isdigit()}
    kept = [n for n, e in statics.items() if e["success_diff_vs_baseline"]["ci95"][0] >= -MARGIN]
    return (min(kept) if kept else None), max(statics)


def statistic(row: dict, name: str) -> float:
    if name == "mean":
        return row["relative"]["mean"]
    if name == "p95":
        return row["relative"]["p95"]
    ci = row.get("relative_mean_ci95")
    return ci[1] if ci else row["relative"]["mean"]


def calibrate_answer(calibration: dict, stat: str, tau: float) -> int:
    """The fewest static N such that it and every slower static candidate are within tolerance (K where none
    is), the rule of calibrate's safe end (fasa.eval.calibrate.safe_end)."""
    k = calibration["base_steps"]
    statics = sorted((int(name[7:]), row) for name, row in calibration["candidates"].items() if row["kind"] == "static")
    answer = k
    for n, row in reversed(statics):
        if statistic(row, stat) > tau:
            break
        answer = min(answer, n)
    return answer


def verdict(n_cal: int, sim: tuple[int | None, int], k: int) -> dict:
    """Safe: calibrate's N at or above the simulator's fastest kept N (above the tested range where none kept);
    within 2x: at most twice it (judged only where the simulator kept one)."""
    kept, tested = sim
    safe = n_cal >= kept if kept is not None else n_cal > tested
    within = (n_cal <= 2 * kept) if kept is not None else None
    return {"calibrate_N": n_cal, "safe": bool(safe), "within_2x": within}


def validate() -> dict:
    cases = []
    for folder, sweep, policy, _sampler, k in CASES:
        path = Path(folder) / "calibration.json"
        if not path.is_file() or not (Path(sweep) / "summary.json").is_file():
            continue  # not calibrated yet, or its static curve is still being measured
        cases.append((case_name(folder), json.loads(path.read_text()), simulator_answer(Path(sweep)), k, sweep, policy))
    fit = [c for c in cases if task_of(c[0]) in FIT_TASKS]
    result = {"statistics": {}}
    for stat, what in STATISTICS.items():
        safe_taus = [t for t in TAUS if all(verdict(calibrate_answer(c[1], stat, t), c[2], c[3])["safe"] for c in fit)]
        tau = max(safe_taus, default=min(TAUS))
        rows = []
        for name, calibration, sim, k, sweep, policy in cases:
            v = verdict(calibrate_answer(calibration, stat, tau), sim, k)
            rows.append(
                {
                    "case": name,
                    "split": "fit" if task_of(name) in FIT_TASKS else "held-out",
                    "policy": policy,
                    "sweep": sweep,
                    "K": k,
                    "simulator_fastest_kept_N": sim[0],
                    "simulator_largest_tested_N": sim[1],
                    **v,
                }
            )
        held_rows = [r for r in rows if r["split"] == "held-out"]
        judged = [r for r in held_rows if r["within_2x"] is not None]
        result["statistics"][stat] = {
            "what": what,
            "tolerance_chosen_on_fit": tau,
            "fit_safe": sum(r["safe"] for r in rows if r["split"] == "fit"),
            "fit_cases": len(fit),
            "held_out_safe": sum(r["safe"] for r in held_rows),
            "held_out_cases": len(held_rows),
            "held_out_safe_rate": sum(r["safe"] for r in held_rows) / len(held_rows) if held_rows else None,
            "held_out_within_2x": sum(bool(r["within_2x"]) for r in judged),
            "held_out_judged_for_2x": len(judged),
            "rows": rows,
        }

    # the fast end as calibrate chose it before: the fewest static N with mean deviation <= 0.5 x noise_spread
    before = []
    for name, calibration, sim, k, _sweep, _policy in cases:
        within = [
            int(m[7:])
            for m, row in calibration["candidates"].items()
            if row["kind"] == "static" and row["relative"]["mean"] <= 0.5
        ]
        before.append({"case": name, **verdict(min(within, default=k), sim, k)})
    result["fast_end_mean_0.5"] = {
        "what": "the fewest static N with mean deviation <= 0.5 x noise_spread (calibrate's recommendation before)",
        "safe": sum(r["safe"] for r in before),
        "cases": len(before),
        "rows": before,
    }

    def score(item: tuple[str, dict]) -> tuple:
        s = item[1]
        within = s["held_out_within_2x"] / s["held_out_judged_for_2x"] if s["held_out_judged_for_2x"] else 0.0
        steps = sum(r["calibrate_N"] / r["K"] for r in s["rows"] if r["split"] == "held-out")
        return (s["held_out_safe_rate"] or 0.0, within, -steps)  # then the fewest steps it recommends

    best = max(result["statistics"].items(), key=score)
    rate = best[1]["held_out_safe_rate"] or 0.0
    judged = best[1]["held_out_judged_for_2x"]
    within_rate = best[1]["held_out_within_2x"] / judged if judged else 0.0
    met = rate >= 0.9 and within_rate >= 0.9
    result.update(
        {
            "command": "python -m lab.calibration_check",
            "split": f"fit: {', '.join(FIT_TASKS)}; held out: every other task",
            "margin_points": 100 * MARGIN,
            "simulator_answer": "the committed static curve's fastest N whose fixed-n paired 95 % interval's lower "
            "end is >= -5 points (none: above its largest N)",
            "target": "held out: calibrate's N at or above the simulator's in >= 90 % of cases, and within 2x of it "
            "in steps (judged where the curve kept one; taken here as >= 90 % of those too)",
            "best_statistic": best[0],
            "target_met": met,
            "conclusion": (
                f"{best[0]} at tolerance {best[1]['tolerance_chosen_on_fit']:g} is safe on "
                f"{best[1]['held_out_safe']} of {best[1]['held_out_cases']} held-out cases and within 2x of the "
                f"simulator's N on {best[1]['held_out_within_2x']} of {judged}"
                + (
                    ""
                    if met
                    else ": safe only by being slow, so no offline criterion meets the target; calibrate reports a "
                    "range (fastest within its tolerance, safe end by this criterion) and recommends the safe end, "
                    "and `fasa tune` is the answer that holds"
                )
            ),
        }
    )
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="store_true", help="measure the calibrations that are missing first")
    parser.add_argument("--out", type=Path, default=ROOT / "validation.json")
    args = parser.parse_args(argv)
    if args.run:
        fasa = str(Path(sys.executable).with_name("fasa"))
        for folder, sweep, policy, sampler, k in CASES:
            if not (Path(folder) / "calibration.json").is_file() and (Path(sweep) / "summary.json").is_file():
                command = calibrate_command(folder, policy, sampler, k)
                print(" ".join(command), flush=True)
                subprocess.run([fasa, *command[1:]], check=True)
    result = validate()
    from fasa.io import write_json_atomic

    write_json_atomic(args.out, result)
    for stat, s in result["statistics"].items():
        print(
            f"{stat:<13} tolerance {s['tolerance_chosen_on_fit']:<5g} fit safe {s['fit_safe']}/{s['fit_cases']}  "
            f"held-out safe {s['held_out_safe']}/{s['held_out_cases']}  within 2x "
            f"{s['held_out_within_2x']}/{s['held_out_judged_for_2x']}"
        )
    print(result["conclusion"])


if __name__ == "__main__":
    main()
