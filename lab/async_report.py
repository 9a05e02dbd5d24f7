"""The asynchronous-execution table and plot (docs/async.md's block, results/async/report.json, results/async/*.png)
from the committed cells of `fasa sweep experiments/async.toml` (results/async/POLICY-SAMPLER-K/D{delay}-{execution}).

Per cell, against the same policy's D = 0 cell (the same env seeds and request noise, so paired): success with its
Wilson 95 % interval and the paired difference; steps to success over the episodes both solved (paired: the same
episodes in both); stall steps per episode (the robot holding for a chunk after the first; the first chunk's wait is
startup, shared by every execution); the seam jump (the action change at a chunk switch) over the mean change between
consecutive actions within a chunk.

    python -m lab.async_report --doc docs/async.md
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

ROOT = Path("results/async")
BLOCK = "async"
CELL = re.compile(r"D(\d+)-(sync|naive|rtc)$")


def _lines(folder: Path) -> dict[int, dict]:
    from fasa.results_io import load_run

    _, lines = load_run(folder)
    return {x["episode"]: x for x in lines}


def _solved_in(line: dict) -> int | None:
    if not line["success"]:
        return None
    return line.get("steps_to_success") or line["env_steps"]


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def cell(folder: Path, reference: dict[int, dict]) -> dict:
    from fasa.stats import paired_difference, wilson_interval

    delay, execution = CELL.match(folder.name).groups()
    lines = _lines(folder)
    common = sorted(set(lines) & set(reference))
    won = [bool(lines[i]["success"]) for i in common]
    base = [bool(reference[i]["success"]) for i in common]
    both = [i for i in common if lines[i]["success"] and reference[i]["success"]]
    seams = [s for i in common for s in lines[i].get("seam_jump", []) if s is not None]
    within = [c for i in common for c in lines[i].get("chunk_change", []) if c is not None]
    steps = _mean([_solved_in(lines[i]) for i in both])
    steps_at_zero = _mean([_solved_in(reference[i]) for i in both])
    return {
        "folder": str(folder),
        "delay": int(delay),
        "execution": execution,
        "episodes": len(common),
        "success_rate": sum(won) / len(won) if won else 0.0,
        "success_ci95": list(wilson_interval(sum(won), len(won))),
        "vs_no_delay": paired_difference(won, base),
        "steps_to_success": steps,
        "steps_to_success_at_d0": steps_at_zero,
        "both_solved": len(both),
        "stall_steps": _mean([lines[i].get("stall_steps", 0) for i in common]),
        "startup_steps": _mean([lines[i].get("startup_steps", 0) for i in common]),
        "seam_jump": _mean(seams),
        "within_chunk_change": _mean(within),
        "seam_ratio": (_mean(seams) / _mean(within)) if seams and within and _mean(within) else None,
    }


def measure(root: Path = ROOT) -> dict:
    policies = {}
    for policy in sorted(p for p in root.iterdir() if p.is_dir() and (p / "D0-sync" / "summary.json").is_file()):
        reference = _lines(policy / "D0-sync")
        cells = [cell(policy / "D0-sync", reference)]
        for folder in sorted(policy.iterdir(), key=lambda f: (len(f.name), f.name)):
            if CELL.match(folder.name) and folder.name != "D0-sync" and (folder / "summary.json").is_file():
                cells.append(cell(folder, reference))
        cells.sort(key=lambda c: (c["delay"], ["sync", "naive", "rtc"].index(c["execution"])))
        policies[policy.name] = cells
    return {"policies": policies, "command": "python -m lab.async_report --doc docs/async.md"}


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def table(result: dict) -> str:
    lines = []
    for policy, cells in result["policies"].items():
        lines += [
            f"**{policy}** ({cells[0]['episodes']} paired episodes per cell, env seeds as its D = 0 run)",
            "",
            "| D | execution | success [95 % CI] | vs D = 0 [95 % CI] | steps to success (at D = 0) | stall steps "
            "| seam jump / within-chunk change |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in cells:
            lo, hi = (100 * x for x in c["success_ci95"])
            d = c["vs_no_delay"]
            dlo, dhi = (100 * x for x in d["ci95"])
            steps = f"{_fmt(c['steps_to_success'], '.1f')} ({_fmt(c['steps_to_success_at_d0'], '.1f')})"
            lines.append(
                f"| {c['delay']} | {c['execution']} | {100 * c['success_rate']:.0f} % [{lo:.0f}, {hi:.0f}] "
                f"| {100 * d['mean']:+.1f} [{dlo:+.1f}, {dhi:+.1f}] | {steps} | {_fmt(c['stall_steps'], '.1f')} "
                f"| {_fmt(c['seam_ratio'], '.2f')} |"
            )
        lines.append("")
    lines.append(f"From `results/async/*/D*-*/` (`{result['command']}`); the plot: `results/async/success.png`.")
    return "\n".join(lines)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = list(result["policies"].items())
    if not policies:
        return
    fig, axes = plt.subplots(1, len(policies), figsize=(4.2 * len(policies), 3.2), squeeze=False)
    for ax, (policy, cells) in zip(axes[0], policies, strict=True):
        zero = next(c for c in cells if c["delay"] == 0)
        for execution, marker in (("sync", "s"), ("naive", "o"), ("rtc", "^")):
            own = [zero] + [c for c in cells if c["execution"] == execution and c["delay"] > 0]
            xs = [c["delay"] for c in own]
            ys = [100 * c["success_rate"] for c in own]
            err = [[100 * (c["success_rate"] - c["success_ci95"][0]) for c in own],
                   [100 * (c["success_ci95"][1] - c["success_rate"]) for c in own]]  # fmt: skip
            ax.errorbar(xs, ys, yerr=err, marker=marker, capsize=2, label=execution)
        ax.set_title(policy, fontsize=9)
        ax.set_xlabel("delay D (control steps)")
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 102)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "report.json")
    parser.add_argument("--doc", type=Path, default=None, help="a page with a 'fasa report async' block to fill")
    args = parser.parse_args(argv)
    from fasa.io import write_json_atomic
    from fasa.reporting.pages import check_block, write_block

    if args.doc is not None:
        check_block(args.doc, BLOCK)
    result = measure()
    write_json_atomic(args.out, result)
    plot(result, args.out.parent / "success.png")
    print(table(result))
    if args.doc is not None:
        write_block(args.doc, table(result), args.out.parent, block=BLOCK)
    return result


if __name__ == "__main__":
    main()
