"""The report's Markdown: tables shaped like the paper's (Table 2, Table 4), the verdicts against the
static schedule of the same budget, the below-the-knee tables and the rows beside the paper's."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from fasa.modes import is_adaptive, parse_mode
from fasa.reporting.knee import KEPT_SUCCESS_FLOOR, fastest_kept, schedule_steps, static_curve_at
from fasa.reporting.labels import pct, run_label, times
from fasa.reporting.paper import PaperRow, paper_rows
from fasa.stats import outcome, paired_between


def main_table(summaries: list[dict], mode: str = "fasa") -> str:
    """Table 2: per task the baseline and FASA success, their average, and FASA's speedup."""
    rows = [s for s in summaries if "baseline" in s["modes"] and mode in s["modes"]]
    if not rows:
        return ""
    head = "| | " + " | ".join(run_label(s) for s in rows) + " | average | speedup |\n"
    head += "|---" * (len(rows) + 3) + "|\n"
    lines = []
    for name in ("baseline", mode):
        rates = [s["modes"][name]["success_rate"] for s in rows]
        speedups = [s["modes"][name]["speedup"] or 1.0 for s in rows]
        label = f"{name} ({rows[0]['sampler']}, K={rows[0]['base_steps']})" if name == "baseline" else name
        lines.append(
            f"| {label} | " + " | ".join(pct(r) for r in rates) + f" | {pct(sum(rates) / len(rates))} | "
            f"{times(sum(speedups) / len(speedups))} |"
        )
    return head + "\n".join(lines) + "\n"


def ablation_table(summary: dict, folder: str | None = None) -> str:
    """Table 4 for one run: every mode's success (with its interval), latency, steps and speedup."""
    source = f" (`{folder}`)" if folder else ""
    out = (
        f"**{run_label(summary)}**{source}, {summary['sampler']} K={summary['base_steps']}, "
        f"{summary['episodes']} episodes\n\n"
        "| mode | success % | 95 % CI | Δ vs baseline (95 % CI) | mean steps | latency ms (mean / p95) "
        "| speedup | step ratio |\n|---|---|---|---|---|---|---|---|\n"
    )
    for mode, m in summary["modes"].items():
        label = mode + (f" (N={m['static_steps']})" if "static_steps" in m and mode.startswith("static-match") else "")
        diff = m.get("success_diff_vs_baseline")
        diff_text = (
            f"{100 * diff['mean']:+.1f} ({100 * diff['ci95'][0]:+.1f}, {100 * diff['ci95'][1]:+.1f})" if diff else "-"
        )
        lo, hi = m["success_ci95"]
        out += (
            f"| {label} | {pct(m['success_rate'])} | {pct(lo)}–{pct(hi)} | {diff_text} | {m['mean_steps']:.1f} | "
            f"{m['latency_ms']['mean']:.0f} / {m['latency_ms']['p95']:.0f} | {times(m['speedup'])} | "
            f"{times(m['step_ratio'])} |\n"
        )
    return out


def provenance(summary: dict) -> str:
    """One italic line: where and how the run was made (machine, workers, denoiser form, rollout)."""
    extras = [f"machine: {summary['machine']}"] if summary.get("machine") else []
    if summary.get("workers"):
        extras.append(f"{summary['workers']} worker(s)")
    extras.append(f"U-Net {summary.get('unet', 'eager')}")
    rollout = summary.get("rollout", 1)
    extras.append(f"rollout {rollout}" + (" (history-dependent: env reused across episodes)" if rollout == 1 else ""))
    return "_" + ", ".join(extras) + "_\n"


@dataclass(frozen=True)
class StaticComparison:
    """An adaptive mode against the static schedule of its own mean budget, on the same episodes."""

    target: str
    static_steps: int
    target_success: float
    static_success: float
    diff: dict
    """paired_difference of target - static successes."""
    latency_ratio: float
    """target mean latency / static mean latency per request."""

    @property
    def verdict(self) -> str:
        return {
            "beats": f"{self.target} beats the static schedule",
            "loses": f"{self.target} loses to the static schedule",
            "ties": f"{self.target} does not beat the static schedule (no difference this run can resolve)",
        }[outcome(self.diff)]


def static_comparisons(summary: dict, lines: list[dict]) -> list[StaticComparison]:
    """One comparison for each static-match:MODE whose MODE ran too."""
    out = []
    for mode, m in summary["modes"].items():
        if parse_mode(mode).kind != "static-match" or m.get("static_steps") is None:
            continue
        target = parse_mode(mode).target
        if target not in summary["modes"]:
            continue
        out.append(
            StaticComparison(
                target=target,
                static_steps=m["static_steps"],
                target_success=summary["modes"][target]["success_rate"],
                static_success=m["success_rate"],
                diff=paired_between(lines, target, mode),
                latency_ratio=summary["modes"][target]["latency_ms"]["mean"] / m["latency_ms"]["mean"],
            )
        )
    return out


def static_verdicts(summary: dict, lines: list[dict]) -> str:
    """For each static-match:MODE, MODE against the static schedule of its own mean budget.

    Success is compared on the same episodes (paired difference with its 95 % interval),
    latency by the two modes' mean per request; the sentence says plainly who wins.
    """
    out = []
    for c in static_comparisons(summary, lines):
        t, lo, hi = (100 * v for v in (c.diff["mean"], *c.diff["ci95"]))
        out.append(
            f"- {c.target} vs static-{c.static_steps} (its mean budget): success "
            f"{pct(c.target_success)} vs {pct(c.static_success)} %, paired difference "
            f"{t:+.1f} ({lo:+.1f}, {hi:+.1f}) over {c.diff['pairs']} episodes, "
            f"latency {c.target} / static {c.latency_ratio:.2f}: **{c.verdict}**."
        )
    return "\n".join(out) + "\n" if out else ""


def static_table(runs: list[tuple[dict, list[dict]]], names: list[str]) -> str:
    """Every run's adaptive modes against their equal-budget static schedules, one row each."""
    rows = []
    tally = Counter()
    for (summary, lines), name in zip(runs, names, strict=True):
        rollout = summary.get("rollout", 1)
        for c in static_comparisons(summary, lines):
            t, lo, hi = (100 * v for v in (c.diff["mean"], *c.diff["ci95"]))
            result = outcome(c.diff)
            tally[result] += 1
            verdict = {"beats": "beats", "loses": "loses", "ties": "no resolvable difference"}[result]
            rows.append(
                f"| {run_label(summary)}, {summary['sampler']} K={summary['base_steps']} (`{name}`) | "
                f"{c.target} | {c.static_steps} | {pct(c.target_success)} | {pct(c.static_success)} | "
                f"{t:+.1f} ({lo:+.1f}, {hi:+.1f}) | {c.latency_ratio:.2f} | {verdict} | {rollout} |"
            )
    if not rows:
        return ""
    head = (
        "| run | adaptive mode | its mean steps N | adaptive success % | static-N success % "
        "| paired Δ (95 % CI) | latency adaptive / static | verdict | rollout |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    # many comparisons at 95 % each: about one in twenty differs by chance alone, so the count matters
    count = (
        f"{len(rows)} {'comparison' if len(rows) == 1 else 'comparisons'}: the adaptive mode ties in "
        f"{tally['ties']} (no resolvable difference), loses in {tally['loses']} and wins in {tally['beats']} "
        "(each at 95 %; chance alone flags about one in twenty).\n"
    )
    return head + "\n".join(rows) + "\n\n" + count


def paper_table(
    runs: list[tuple[dict, list[dict]]], names: list[str], sampler: str, rows: dict[str, PaperRow] | None = None
) -> str:
    """The paper's row for ``sampler`` and, below it, every run of that sampler with the row's FASA mode:
    baseline and FASA success, the paired difference, the steps, and FASA against the static schedule
    of its own mean budget (static-match:MODE, where the run has it). ``rows``: the paper's rows
    (default: the shipped paper_rows.json)."""
    paper = (paper_rows() if rows is None else rows)[sampler]
    lines_out = []
    for (summary, lines), name in zip(runs, names, strict=True):
        if summary["sampler"] != sampler or "baseline" not in summary["modes"] or paper.mode not in summary["modes"]:
            continue
        base, fasa = summary["modes"]["baseline"], summary["modes"][paper.mode]
        d = fasa["success_diff_vs_baseline"]
        versus = "-"
        for c in (c for c in static_comparisons(summary, lines) if c.target == paper.mode):
            versus = (
                f"static-{c.static_steps}: {pct(c.static_success)} "
                f"(Δ {100 * c.diff['mean']:+.1f}, {100 * c.diff['ci95'][0]:+.1f} to {100 * c.diff['ci95'][1]:+.1f})"
            )
        lo, hi = base["success_ci95"]
        lines_out.append(
            f"| `{Path(summary['policy']).name}` (`{name}`) | {run_label(summary)}, {summary['episodes']} "
            f"paired episodes, seeds from {summary.get('seed', 1000)} | {summary['base_steps']} "
            f"| {pct(base['success_rate'])} ({pct(lo)}–{pct(hi)}) "
            f"| {pct(fasa['success_rate'])} | {100 * d['mean']:+.1f} ({100 * d['ci95'][0]:+.1f}, "
            f"{100 * d['ci95'][1]:+.1f}) "
            f"| {fasa['mean_steps']:.2f} | {times(fasa['step_ratio'])} (steps) | {versus} |"
        )
    if not lines_out:
        return ""
    steps = f"{paper.fasa_steps:.2f}" if paper.fasa_steps is not None else "-"
    ratio = paper.baseline_steps / paper.fasa_steps if paper.fasa_steps else None
    speed = f"{times(ratio)} (steps)" if ratio else f"{times(paper.speedup)} (as reported)"
    head = (
        f"| policy | setting | K | baseline success % | {paper.mode} success % | paired Δ (95 % CI) "
        f"| {paper.mode} mean steps | speedup | {paper.mode} vs static of its mean steps (paired Δ, 95 % CI) |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
        f"| {paper.label} | {paper.setting} | {paper.baseline_steps} | {paper.baseline_success:.2f} "
        f"| {paper.fasa_success:.2f} | - | {steps} | {speed} | not reported |\n"
    )
    return head + "\n".join(lines_out) + "\n"


def knee_table(summary: dict, lines: list[dict], folder: str | None = None) -> str:
    """Success against mean steps: every static schedule and adaptive mode, the fastest that keep success,
    and each adaptive mode against the static schedule nearest below its mean budget (paired)."""
    statics = [m for m in summary["modes"] if parse_mode(m).kind == "static"]
    if len(statics) < 2:
        return ""
    fastest = fastest_kept(summary)
    out = [
        f"**{run_label(summary)}**{f' (`{folder}`)' if folder else ''}, {summary['sampler']} "
        f"K={summary['base_steps']}, {summary['episodes']} paired episodes: the fastest schedule whose paired "
        f"success difference to the baseline has a lower 95 % bound of at least {100 * KEPT_SUCCESS_FLOOR:+.0f} "
        "points\n",
        "| kind | fastest that keeps success | mean steps | success % | Δ vs baseline (95 % CI) | speedup |",
        "|---|---|---|---|---|---|",
    ]
    for kind in ("static", "adaptive"):
        mode = fastest[kind]
        if mode is None:
            out.append(f"| {kind} | none | - | - | - | - |")
            continue
        m = summary["modes"][mode]
        d = m["success_diff_vs_baseline"]
        out.append(
            f"| {kind} | {mode} | {m['mean_steps']:.1f} | {pct(m['success_rate'])} | "
            f"{100 * d['mean']:+.1f} ({100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}) | {times(m['speedup'])} |"
        )
    rows = []
    for mode in (m for m in summary["modes"] if is_adaptive(m)):
        steps = schedule_steps(summary, mode)
        below = [s for s in statics if schedule_steps(summary, s) <= steps]
        if not below:
            continue
        static = max(below, key=lambda s: schedule_steps(summary, s))
        d = paired_between(lines, mode, static)
        lo, hi = d["ci95"]
        verdict = {"beats": "beats it", "loses": "loses to it", "ties": "no resolvable difference"}[outcome(d)]
        curve = static_curve_at(summary, statics, steps)
        above = [s for s in statics if schedule_steps(summary, s) >= steps]
        if above:
            # the fewest-steps static that spends at least as much: this comparison leans the static's way
            upper = min(above, key=lambda s: schedule_steps(summary, s))
            u = paired_between(lines, mode, upper)
            verdict_up = {"beats": "beats it", "loses": "loses to it", "ties": "no resolvable difference"}[outcome(u)]
            upward = (
                f"{upper} | {pct(summary['modes'][upper]['success_rate'])} | {100 * u['mean']:+.1f} "
                f"({100 * u['ci95'][0]:+.1f}, {100 * u['ci95'][1]:+.1f}) | {verdict_up} |"
            )
        else:
            upward = "- | - | - | - |"
        rows.append(
            f"| {mode} | {steps:.2f} | {pct(summary['modes'][mode]['success_rate'])} | {static} | "
            f"{pct(summary['modes'][static]['success_rate'])} | {100 * d['mean']:+.1f} ({100 * lo:+.1f}, "
            f"{100 * hi:+.1f}) | {verdict} | {'-' if curve is None else pct(curve)} | {upward}"
        )
    if rows:
        out += [
            "",
            "Each adaptive mode against the static schedule with the most steps that is still no more than its mean "
            "(the adaptive mode spends at least as much, so this comparison leans its way), the static curve "
            "interpolated linearly to the adaptive mode's own mean steps (a reference, not a paired figure), and the "
            "static schedule with the fewest steps that is at least its mean (the static spends at least as much: "
            "a win there is a win at no more denoiser calls):\n",
            "| adaptive mode | mean steps | success % | static below | success % | paired Δ (95 % CI) | verdict "
            "| static curve at its mean steps, % | static above | success % | paired Δ (95 % CI) | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
            *rows,
        ]
    return "\n".join(out) + "\n"


def knee_headline(runs: list[tuple[dict, list[dict]]], names: list[str]) -> str:
    """One row per run with a static curve: the fastest static and adaptive schedules that keep success."""
    rows = []
    for (summary, _), name in zip(runs, names, strict=True):
        if sum(parse_mode(m).kind == "static" for m in summary["modes"]) < 2:
            continue
        cells = []
        for kind, mode in fastest_kept(summary).items():
            if mode is None:
                ran = any(is_adaptive(m) == (kind == "adaptive") for m in summary["modes"] if m != "baseline")
                cells.append(f"none of the {kind} ones" if ran else f"no {kind} schedule in this run")
                continue
            m = summary["modes"][mode]
            lo = 100 * m["success_diff_vs_baseline"]["ci95"][0]
            cells.append(
                f"{mode}: {m['mean_steps']:.1f} steps, {pct(m['success_rate'])} % (Δ ≥ {lo:+.1f}), "
                f"{times(m['speedup'])}"
            )
        base = summary["modes"]["baseline"]
        rows.append(
            f"| {run_label(summary)}, {summary['sampler']} K={summary['base_steps']} (`{name}`) | "
            f"{summary['episodes']} | {pct(base['success_rate'])} | {cells[0]} | {cells[1]} |"
        )
    if not rows:
        return ""
    return (
        "| run | paired episodes | baseline success % | fastest static that keeps success | "
        "fastest adaptive that keeps success |\n|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
