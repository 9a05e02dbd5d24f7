"""The search of `fasa tune` replayed on committed sweeps: what it would have answered, and with how many
episodes, had it asked the sweep's episodes instead of the simulator.

Every committed run folder holding the baseline and at least two static schedules is a paired sweep: episode
i of every mode ran on env seed SEED + i with the same sampler noise. The replay runs
:class:`~fasa.tuning.sequential.Search` over the sweep's static N (the candidates it has; tune proper would
test every N in 1..K-1) and answers each request for episode i of a mode from the sweep's line. Pairs are
capped at the sweep's episodes. The sweep's own answer is the contract's "kept" on its fixed-n paired interval
(`fasa eval`'s: lower 95 % bound >= -margin), with no correction for its many comparisons.

``python -m fasa.tuning.replay --out results/tune/replay.json`` regenerates the committed file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DEFAULT_ROOTS = ("results/knee", "results/eval", "results/metaworld/eval", "results/lerobot/eval")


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


def replay(folder: Path, margin: float = 0.05, max_pairs: int = 400, block: int = 10, max_episodes: int = 3000):
    """The search's answer on one sweep, beside the sweep's own."""
    from fasa.results_io import load_run
    from fasa.tuning.sequential import Plan, run_search

    summary, lines = load_run(folder)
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
    plan = Plan(k, tuple(statics), (), margin=margin, block=block, max_pairs=pairs, max_episodes=max_episodes)
    search = run_search(plan, lambda mode, i: wins[mode][i])
    answer = search.answer()

    def calls(mode: str) -> float:
        return summary["modes"][mode]["mean_steps"]

    sweep_static = sweep_answer(summary, margin)
    sweep_any = sweep_answer(summary, margin, statics_only=False)
    tune_calls = float(k) if answer == "baseline" else calls(answer)
    sweep_calls = float(k) if sweep_static == "baseline" else calls(sweep_static)
    agreement = "same" if answer == sweep_static else "slower (safer)" if tune_calls > sweep_calls else "faster"
    same_modes = {"baseline", *(f"static-{n}" for n in statics)}
    return {
        "folder": str(folder),
        "task": summary["task"],
        "policy": summary["policy"],
        "sampler": summary["sampler"],
        "base_steps": k,
        "candidates": [f"static-{n}" for n in statics],
        "tune_answer": answer,
        "tune_calls": tune_calls,
        "tune_episodes": search.episodes,
        "tune_candidates": {
            name: {"status": c.note, "pairs": len(c.d)} for name, c in search.candidates.items() if c.status
        },
        "sweep_static_answer": sweep_static,
        "sweep_any_answer": sweep_any,
        "agreement": agreement,
        "sweep_episodes_same_candidates": sum(len(wins[m]) for m in same_modes if m in wins),
        "sweep_episodes_all_modes": len(lines),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/tune/replay.json"))
    parser.add_argument("--margin", type=float, default=5.0, help="points")
    args = parser.parse_args(argv)
    rows = [replay(folder, margin=args.margin / 100) for folder in sweep_folders()]
    spent = sum(r["tune_episodes"] for r in rows)
    same = sum(r["sweep_episodes_same_candidates"] for r in rows)
    result = {
        "command": f"python -m fasa.tuning.replay --out {args.out}"
        + (f" --margin {args.margin:g}" * (args.margin != 5)),
        "margin_points": args.margin,
        "note": "the search of fasa tune answered from committed sweeps (the sweep's static N as candidates, pairs "
        "capped at its episodes); the sweep's answer is its fastest static N whose fixed-n paired 95 % interval's "
        "lower end is >= -margin",
        "sweeps": len(rows),
        "agreement": {k: sum(r["agreement"] == k for r in rows) for k in ("same", "slower (safer)", "faster")},
        "episodes_ratio": spent / same if same else None,
        "mean_episodes_ratio": sum(r["tune_episodes"] / r["sweep_episodes_same_candidates"] for r in rows) / len(rows),
        "rows": rows,
    }
    from fasa.io import write_json_atomic

    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)
    for r in rows:
        print(
            f"{r['folder']:<58} tune {r['tune_answer']:<10} ({r['tune_episodes']:>5} ep)  sweep "
            f"{r['sweep_static_answer']:<10} ({r['sweep_episodes_same_candidates']:>5} ep)  {r['agreement']}"
        )
    print(f"agreement {result['agreement']}; episodes {spent} against {same} ({100 * result['episodes_ratio']:.0f} %)")


if __name__ == "__main__":
    main()
