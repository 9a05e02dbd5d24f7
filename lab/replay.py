"""The search of `fasa tune` replayed on committed sweeps: what it would have answered, and with how many
episodes, had it asked the sweep's episodes instead of the simulator.

Every committed run folder holding the baseline and at least two static schedules is a paired sweep: episode
i of every mode ran on env seed SEED + i with the same sampler noise. The replay runs
:class:`~fasa.tuning.sequential.Search` over the sweep's static N (the candidates it has; tune proper would
test every N in 1..K-1) and answers each request for episode i of a mode from the sweep's line. Pairs are
capped at the sweep's episodes. Each candidate is priced at the share of alpha that tune's own candidate set
(every N in 1..K-1 and its default adaptive candidate) gives it, not at the larger share the sweep's few N
would get, so the replay spends what tune would spend on those N.

The sweep's cost it is held against (:func:`covered_episodes`): the episodes of the sweep's modes that tune's
candidates cover, i.e. the baseline, its static N < K and any of tune's default adaptive candidates it ran.
Modes tune does not test (fasa, fasa-plus without the probe, static-match, ...) were run for other questions
and are not counted; ``sweep_episodes_all_modes`` gives all of them for reference. The sweep's own answer is
the contract's "kept" on its fixed-n paired interval (`fasa eval`'s: lower 95 % bound >= -margin), with no
correction for its many comparisons.

The committed `fasa tune` runs are replayed too (:func:`replay_tune_run`): their own episodes through the present
search, where they hold every episode it asks for.

``python -m lab.replay --out results/tune/replay.json`` regenerates the committed file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DEFAULT_ROOTS = (
    "results/knee",
    "legacy/results/knee",
    "results/eval",
    "legacy/results/eval",
    "results/metaworld/eval",
    "results/lerobot/eval",
)
"""Where committed sweeps are; legacy/ holds those of the retired first-recipe U-Nets and flow policies."""


def sweep_folders(roots: tuple[str, ...] = DEFAULT_ROOTS) -> list[Path]:
    """Run folders with a summary, a baseline and at least two static schedules."""
    found = []
    for root in roots:
        for summary in sorted(Path(root).glob("*/summary.json")):
            modes = json.loads(summary.read_text()).get("modes", {})
            statics = [m for m in modes if m.startswith("static-") and m[7:].isdigit()]
            if "baseline" in modes and len(statics) >= 2:
                found.append(summary.parent)
    return found


def kept_by_sweep(summary: dict, mode: str, margin: float = 0.05) -> bool:
    """The contract's "kept" on a sweep's fixed-n paired interval (`fasa eval`'s), with no correction."""
    diff = summary["modes"][mode].get("success_diff_vs_baseline")
    return diff is not None and diff["ci95"][0] >= -margin


def sweep_answer(summary: dict, margin: float = 0.05, statics_only: bool = True) -> str:
    """A sweep's fastest kept mode (its static N only, or any mode), by mean calls; the baseline where none is."""
    k = summary["base_steps"]
    modes = [
        m
        for m in summary["modes"]
        if m != "baseline"
        and (not statics_only or (m.startswith("static-") and m[7:].isdigit() and int(m[7:]) < k))
        and kept_by_sweep(summary, m, margin)
    ]
    return min(modes, key=lambda m: summary["modes"][m]["mean_steps"], default="baseline")


def tune_adaptive(run: dict) -> tuple[str, ...]:
    """The adaptive candidates `fasa tune` would add by default for the policy a run folder measured (the shipped
    checkpoints carry the MotionIndex statistics fasa-plus needs; a foreign format gets none)."""
    from fasa.tuning.candidates import default_adaptive

    return default_adaptive(run["base_steps"], run["sampler"], {"recorded": True}, run.get("policy_format", "fasa"))


def covered_modes(summary: dict, run: dict) -> list[str]:
    """The sweep's modes that tune's default candidates cover: the baseline, static N < K, tune's adaptive ones."""
    k = summary["base_steps"]
    tune_modes = {"baseline", *(f"static-{n}" for n in range(1, k)), *tune_adaptive(run)}
    return [m for m in summary["modes"] if m in tune_modes]


def covered_episodes(folder: Path, summary: dict | None = None, lines: list[dict] | None = None) -> dict:
    """A sweep's episodes in the modes tune's candidates cover (the cost tune is held against) and in all modes."""
    from fasa.results_io import RUN_FILE, load_run

    if summary is None or lines is None:
        summary, lines = load_run(folder)
    run = json.loads((Path(folder) / RUN_FILE).read_text())
    covered = set(covered_modes(summary, run))
    return {
        "covered_modes": sorted(covered, key=lambda m: (m != "baseline", len(m), m)),
        "covered": sum(1 for line in lines if line["mode"] in covered),
        "all_modes": len(lines),
    }


def replay(
    folder: Path,
    margin: float = 0.05,
    max_pairs: int = 400,
    block: int = 10,
    max_episodes: int = 3000,
    priced_as_tune: bool = True,
):
    """The search's answer on one sweep, beside the sweep's own. ``priced_as_tune``: each candidate at the share of
    alpha tune's full candidate set gives it (False: the split over the sweep's own N, as the replay did before)."""
    from fasa.results_io import RUN_FILE, load_run
    from fasa.tuning.sequential import Plan, run_search

    summary, lines = load_run(folder)
    run = json.loads((Path(folder) / RUN_FILE).read_text())
    k = summary["base_steps"]
    wins: dict[str, dict[int, tuple[bool, float, int]]] = {}
    for line in lines:
        wins.setdefault(line["mode"], {})[line["episode"]] = (
            bool(line["success"]),
            float(sum(line["steps"])),
            len(line["steps"]),
        )
    statics = sorted(int(m[7:]) for m in summary["modes"] if m.startswith("static-") and m[7:].isdigit())
    statics = [n for n in statics if n < k]
    pairs = min(len(wins["baseline"]), max_pairs)
    plan = Plan(
        k,
        tuple(statics),
        (),
        margin=margin,
        block=block,
        max_pairs=pairs,
        max_episodes=max_episodes,
        split_over=(tuple(range(1, k)), tune_adaptive(run)) if priced_as_tune else None,
    )
    search = run_search(plan, lambda mode, i: wins[mode][i])
    answer = search.answer()

    def calls(mode: str) -> float:
        return summary["modes"][mode]["mean_steps"]

    sweep_static = sweep_answer(summary, margin)
    sweep_any = sweep_answer(summary, margin, statics_only=False)
    tune_calls = float(k) if answer == "baseline" else calls(answer)
    sweep_calls = float(k) if sweep_static == "baseline" else calls(sweep_static)
    agreement = "same" if answer == sweep_static else "slower (safer)" if tune_calls > sweep_calls else "faster"
    cost = covered_episodes(folder, summary, lines)
    return {
        "folder": str(folder),
        "task": summary["task"],
        "policy": summary["policy"],
        "sampler": summary["sampler"],
        "base_steps": k,
        "pairs": pairs,
        "candidates": [f"static-{n}" for n in statics],
        "tune_answer": answer,
        "tune_calls": tune_calls,
        "tune_episodes": search.episodes,
        "tune_candidates": {
            name: {"status": c.note, "pairs": len(c.d), "alpha": c.alpha}
            for name, c in search.candidates.items()
            if c.status
        },
        "sweep_static_answer": sweep_static,
        "sweep_any_answer": sweep_any,
        "agreement": agreement,
        "sweep_covered_modes": cost["covered_modes"],
        "sweep_episodes_covered": cost["covered"],
        "sweep_episodes_all_modes": cost["all_modes"],
        "episodes_ratio": search.episodes / cost["covered"],
    }


TUNE_ROOTS = ("results/tune", "legacy/results/tune")
"""Where the finished `fasa tune` runs are (a schedule.json each), replayed through the present search on their own
episodes (:func:`replay_tune_run`)."""


def replay_tune_run(folder: Path) -> dict:
    """A committed tune run's episodes fed to the present search with the run's own plan (candidates, margin, block,
    pair cap, episode budget), in the search's order: the answer and the episodes it would have spent, where every
    episode it asks for is in the run (``complete``); else the first it lacks (an earlier search stopped testing
    that candidate sooner), what it had spent until then and the fastest candidate it had kept by then."""
    from fasa.io import read_json_lines
    from fasa.modes import parse_mode
    from fasa.results_io import EPISODES_FILE, RUN_FILE
    from fasa.schedule_file import SCHEDULE_FILE
    from fasa.tuning.sequential import Plan, Search, resume

    folder = Path(folder)
    run = json.loads((folder / RUN_FILE).read_text())
    lines, _ = read_json_lines(folder / EPISODES_FILE)
    known = {(x["mode"], x["episode"]): (bool(x["success"]), float(sum(x["steps"])), len(x["steps"])) for x in lines}
    names = run["candidates"]
    plan = Plan(
        run["base_steps"],
        tuple(sorted(parse_mode(m).steps for m in names if parse_mode(m).kind == "static")),
        tuple(m for m in names if parse_mode(m).kind != "static"),
        margin=run["margin"] / 100,
        block=run["block"],
        max_pairs=run["max_pairs"],
        max_episodes=run["max_episodes"],
    )
    search = Search(plan)
    step = resume(search, known)
    schedule_path = folder / SCHEDULE_FILE
    recorded = json.loads(schedule_path.read_text()) if schedule_path.is_file() else None
    return {
        "folder": str(folder),
        "recorded_answer": recorded["mode"] if recorded else None,
        "recorded_episodes": len(lines),
        "recorded_procedure_version": recorded["search"].get("procedure_version", 1) if recorded else None,
        "complete": step is None,
        "answer": search.answer() if step is None else None,
        "kept_so_far": search.answer(),
        "episodes": search.episodes,
        "lacks": None if step is None else f"{step.candidate} pairs {step.start}-{step.stop - 1}",
        "candidates": {n: {"status": c.note, "pairs": len(c.d)} for n, c in search.candidates.items() if c.status},
    }


def ratios(rows: list[dict]) -> dict:
    """Episodes against the sweeps': in all, on average per sweep, and per size of sweep (pairs per mode)."""
    spent = sum(r["tune_episodes"] for r in rows)
    covered = sum(r["sweep_episodes_covered"] for r in rows)
    by_pairs = {}
    for n in sorted({r["pairs"] for r in rows}, reverse=True):
        group = [r for r in rows if r["pairs"] == n]
        by_pairs[str(n)] = {
            "sweeps": len(group),
            "mean_episodes_ratio": sum(r["episodes_ratio"] for r in group) / len(group),
            "agreement": {k: sum(r["agreement"] == k for r in group) for k in ("same", "slower (safer)", "faster")},
        }
    return {
        "episodes": spent,
        "sweep_episodes_covered": covered,
        "episodes_ratio": spent / covered if covered else None,
        "mean_episodes_ratio": sum(r["episodes_ratio"] for r in rows) / len(rows) if rows else None,
        "by_pairs_per_mode": by_pairs,
    }


def main(argv: list[str] | None = None) -> None:
    from fasa.tuning.sequential import PROCEDURE_VERSION

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/tune/replay.json"))
    parser.add_argument("--margin", type=float, default=5.0, help="points")
    args = parser.parse_args(argv)
    folders = sweep_folders()
    rows = [replay(folder, margin=args.margin / 100) for folder in folders]
    summary = ratios(rows)
    own = [replay(folder, margin=args.margin / 100, priced_as_tune=False) for folder in folders]
    result = {
        "command": f"python -m lab.replay --out {args.out}" + (f" --margin {args.margin:g}" * (args.margin != 5)),
        "procedure_version": PROCEDURE_VERSION,
        "margin_points": args.margin,
        "note": "the search of fasa tune answered from committed sweeps (the sweep's static N as candidates, each "
        "at the share of alpha tune's full candidate set gives it, pairs capped at the sweep's episodes); the "
        "sweep's cost is its episodes in the modes tune's candidates cover (baseline, static N < K, tune's "
        "default adaptive candidate); the sweep's answer is its fastest static N whose fixed-n paired 95 % "
        "interval's lower end is >= -margin",
        "sweeps": len(rows),
        "agreement": {k: sum(r["agreement"] == k for r in rows) for k in ("same", "slower (safer)", "faster")},
        **summary,
        "at_the_sweeps_own_shares": {
            "what": "the same replay with alpha split over the sweep's own N only (fewer candidates, larger shares), "
            "as replay.json was measured before the split over left-antichains",
            "agreement": {k: sum(r["agreement"] == k for r in own) for k in ("same", "slower (safer)", "faster")},
            **{key: value for key, value in ratios(own).items() if key != "by_pairs_per_mode"},
            "answers": {r["folder"]: [r["tune_answer"], r["tune_episodes"]] for r in own},
        },
        "rows": rows,
        "tune_runs": [  # the finished ones: a run still going would be read part-way
            replay_tune_run(path.parent) for root in TUNE_ROOTS for path in sorted(Path(root).glob("*/schedule.json"))
        ],
    }
    from fasa.io import write_json_atomic

    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)
    for r in rows:
        print(
            f"{r['folder']:<58} tune {r['tune_answer']:<10} ({r['tune_episodes']:>5} ep)  sweep "
            f"{r['sweep_static_answer']:<10} ({r['sweep_episodes_covered']:>5} ep)  {r['episodes_ratio']:.2f}  "
            f"{r['agreement']}"
        )
    for t in result["tune_runs"]:
        now = f"{t['answer']} in {t['episodes']}" if t["complete"] else f"lacks {t['lacks']} (at {t['episodes']})"
        print(f"{t['folder']:<58} ran {t['recorded_answer']} in {t['recorded_episodes']}; now {now}")
    print(
        f"agreement {result['agreement']}; episodes {summary['episodes']} against {summary['sweep_episodes_covered']} "
        f"({100 * summary['episodes_ratio']:.0f} %); mean ratio {summary['mean_episodes_ratio']:.2f}; "
        + ", ".join(f"{n} pairs: {g['mean_episodes_ratio']:.2f}" for n, g in summary["by_pairs_per_mode"].items())
    )


if __name__ == "__main__":
    main()
