"""`fasa report DIR...`: tables shaped like the paper's (Table 2, Table 4) and plots.

Reads the ``summary.json`` and ``episodes.jsonl`` that `fasa eval` writes; writes
``report.md``, ``fig3_<run folder>.png`` (one episode's steps, bounds and signals) and
``success_latency_<run folder>.png`` (every mode on the success-latency plane, static budgets as
a curve) into OUT.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import tyro

from fasa.errors import UsageError
from fasa.eval.modes import is_adaptive, parse_mode
from fasa.eval.results import SUMMARY_FILE, count_lines, load_run
from fasa.eval.summary import outcome, paired_between


@dataclass(frozen=True)
class ReportArgs:
    """Render Markdown tables and PNG plots from `fasa eval` result folders."""

    dirs: tyro.conf.Positional[tuple[Path, ...]]
    """Result folders of `fasa eval` (one per task and sampler)."""
    out: Path = Path("results/report")
    mode: str = "fasa"
    """Mode whose episode the Fig. 3 plot shows."""
    episode: int = 0
    """Episode index the Fig. 3 plot shows."""
    readme: Path | None = None
    """Also write the headline tables (success and speedup per sampler) into this Markdown
    file, between the lines `<!-- fasa report: begin -->` and `<!-- fasa report: end -->`."""
    doc: Path | None = None
    """Also write the whole report (every run's table, verdicts and plots) between the same
    markers of this Markdown file (the reproduction document, docs/reproduction.md)."""
    block: str | None = None
    """Fill the block named NAME instead, between `<!-- fasa report NAME: begin -->` and
    `<!-- fasa report NAME: end -->` (one document can hold several reports, e.g. metaworld)."""

    def __post_init__(self) -> None:
        if not self.dirs:
            raise UsageError("fasa report needs at least one result folder of `fasa eval`")
        if self.episode < 0:
            raise UsageError(f"--episode must be >= 0, got {self.episode}")
        parse_mode(self.mode)
        if self.block is not None and not self.block.replace("-", "").isalnum():
            raise UsageError(f"--block must be letters, digits and dashes, got {self.block!r}")
        for document in (self.readme, self.doc):
            if document is not None:
                check_block(Path(document), self.block)


def run_label(summary: dict) -> str:
    """The task, marked when the policy sees camera frames (a state and an rgb run may share a task)."""
    observation = summary.get("observation", "state")
    return summary["task"] if observation == "state" else f"{summary['task']} ({observation})"


def _pct(value: float) -> str:
    return f"{100 * value:.1f}"


def _x(value: float | None) -> str:
    return f"{value:.2f}x" if value else "-"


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
            f"| {label} | " + " | ".join(_pct(r) for r in rates) + f" | {_pct(sum(rates) / len(rates))} | "
            f"{_x(sum(speedups) / len(speedups))} |"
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
            f"| {label} | {_pct(m['success_rate'])} | {_pct(lo)}–{_pct(hi)} | {diff_text} | {m['mean_steps']:.1f} | "
            f"{m['latency_ms']['mean']:.0f} / {m['latency_ms']['p95']:.0f} | {_x(m['speedup'])} | "
            f"{_x(m['step_ratio'])} |\n"
        )
    return out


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
            f"{_pct(c.target_success)} vs {_pct(c.static_success)} %, paired difference "
            f"{t:+.1f} ({lo:+.1f}, {hi:+.1f}) over {c.diff['pairs']} episodes, "
            f"latency {c.target} / static {c.latency_ratio:.2f}: **{c.verdict}**."
        )
    return "\n".join(out) + "\n" if out else ""


def run_names(folders: list[Path]) -> list[str]:
    """A name per run folder, unique within one report: the folder's name, with its parent's
    in front where two folders share a name (results/eval/X and results/knee/X)."""
    counts: dict[str, int] = {}
    for folder in folders:
        counts[folder.name] = counts.get(folder.name, 0) + 1
    return [f"{f.parent.name}-{f.name}" if counts[f.name] > 1 else f.name for f in folders]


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
                f"{c.target} | {c.static_steps} | {_pct(c.target_success)} | {_pct(c.static_success)} | "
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


def plot_episode(lines: list[dict], mode: str, episode: int, path: Path, title: str) -> Path:
    """The paper's Fig. 3: steps per request within the [s_min, s_max] band, and the signals below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matches = [x for x in lines if x["mode"] == mode and x["episode"] == episode]
    if not matches:
        raise ValueError(f"no episode {episode} of mode {mode!r} in the results")
    ep = matches[0]
    t = list(range(len(ep["steps"])))

    def clean(values):
        return [float("nan") if v is None else v for v in values]

    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True, height_ratios=[2, 1, 1, 1])
    axes[0].fill_between(t, ep["s_min"], ep["s_max"], alpha=0.25, step="mid", label="[s_min, s_max]")
    axes[0].step(t, ep["steps"], where="mid", color="C3", label="steps")
    axes[0].set_ylabel("denoising steps")
    axes[0].legend(loc="upper right")
    axes[0].set_title(
        f"{title}: {mode}, episode {episode} (seed {ep['seed']}, {'success' if ep['success'] else 'failure'})"
    )
    axes[1].plot(t, ep["force_norm"], color="C1")
    axes[1].set_ylabel("|F| (N)")
    axes[2].plot(t, clean(ep["delta_vision"]), color="C2", label="δ vision")
    axes[2].plot(t, clean(ep["delta_force"]), color="C1", ls="--", label="δ force")
    axes[2].set_ylabel("δ = −cos")
    axes[2].legend(loc="upper right")
    axes[3].plot(t, clean(ep["motion_index"]), color="C4")
    axes[3].set_ylabel("MotionIndex")
    axes[3].set_xlabel("action request")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_success_latency(summary: dict, path: Path) -> Path:
    """Success against mean latency: each mode a point, the static budgets joined as a curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    static = []
    for mode, m in summary["modes"].items():
        x, y = m["latency_ms"]["mean"], 100 * m["success_rate"]
        lo, hi = (100 * v for v in m["success_ci95"])
        if parse_mode(mode).kind in ("static", "static-match"):
            static.append((x, y, m.get("static_steps") or mode))
            ax.errorbar(
                x, y, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="s", color="gray", alpha=0.6, capsize=2
            )
            continue
        ax.errorbar(x, y, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="o", capsize=3, label=mode)
    if "baseline" in summary["modes"]:
        b = summary["modes"]["baseline"]
        static.append((b["latency_ms"]["mean"], 100 * b["success_rate"], summary["base_steps"]))
    if len(static) > 1:
        static.sort()
        ax.plot([s[0] for s in static], [s[1] for s in static], color="gray", ls="--", label="static budgets")
        for x, y, n in static:
            ax.annotate(f"N={n}", (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7, color="gray")
    ax.set_xlabel("mean latency per request (ms)")
    ax.set_ylabel("success %")
    ax.set_title(f"{run_label(summary)}, {summary['sampler']} K={summary['base_steps']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's results, as the paper prints it (a citation, not a measurement)."""

    label: str
    setting: str
    mode: str
    """The FASA mode of the row (Table 3's Evo-1 row is vision-only: fasa-force-free)."""
    baseline_steps: int
    baseline_success: float
    fasa_success: float
    fasa_steps: float | None
    speedup: float | None


PAPER_ROWS = {
    "dpm": PaperRow("RDT, paper Table 2", "ManiSkill3, its tasks' average", "fasa", 5, 86.11, 87.50, None, 1.23),
    "euler": PaperRow("Evo-1, paper Table 3", "LIBERO, vision only", "fasa-force-free", 32, 93.0, 93.5, 19.79, None),
}
"""The paper's rows beside which the report sets this project's runs of the same sampler: an RDT-style
transformer with DPM-Solver++ (Table 2) and a flow-matching policy with Euler steps (Table 3)."""


def paper_table(runs: list[tuple[dict, list[dict]]], names: list[str], sampler: str) -> str:
    """The paper's row for ``sampler`` and, below it, every run of that sampler with the row's FASA mode:
    baseline and FASA success, the paired difference, the steps, and FASA against the static schedule
    of its own mean budget (static-match:MODE, where the run has it)."""
    paper = PAPER_ROWS[sampler]
    rows = []
    for (summary, lines), name in zip(runs, names, strict=True):
        if summary["sampler"] != sampler or "baseline" not in summary["modes"] or paper.mode not in summary["modes"]:
            continue
        base, fasa = summary["modes"]["baseline"], summary["modes"][paper.mode]
        d = fasa["success_diff_vs_baseline"]
        versus = "-"
        for c in (c for c in static_comparisons(summary, lines) if c.target == paper.mode):
            versus = (
                f"static-{c.static_steps}: {_pct(c.static_success)} "
                f"(Δ {100 * c.diff['mean']:+.1f}, {100 * c.diff['ci95'][0]:+.1f} to {100 * c.diff['ci95'][1]:+.1f})"
            )
        lo, hi = base["success_ci95"]
        rows.append(
            f"| `{Path(summary['policy']).name}` (`{name}`) | {run_label(summary)}, {summary['episodes']} "
            f"paired episodes, seeds from {summary.get('seed', 1000)} | {summary['base_steps']} "
            f"| {_pct(base['success_rate'])} ({_pct(lo)}–{_pct(hi)}) "
            f"| {_pct(fasa['success_rate'])} | {100 * d['mean']:+.1f} ({100 * d['ci95'][0]:+.1f}, "
            f"{100 * d['ci95'][1]:+.1f}) "
            f"| {fasa['mean_steps']:.2f} | {_x(fasa['step_ratio'])} (steps) | {versus} |"
        )
    if not rows:
        return ""
    steps = f"{paper.fasa_steps:.2f}" if paper.fasa_steps is not None else "-"
    ratio = paper.baseline_steps / paper.fasa_steps if paper.fasa_steps else None
    speed = f"{_x(ratio)} (steps)" if ratio else f"{_x(paper.speedup)} (as reported)"
    head = (
        f"| policy | setting | K | baseline success % | {paper.mode} success % | paired Δ (95 % CI) "
        f"| {paper.mode} mean steps | speedup | {paper.mode} vs static of its mean steps (paired Δ, 95 % CI) |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
        f"| {paper.label} | {paper.setting} | {paper.baseline_steps} | {paper.baseline_success:.2f} "
        f"| {paper.fasa_success:.2f} | - | {steps} | {speed} | not reported |\n"
    )
    return head + "\n".join(rows) + "\n"


KEPT_SUCCESS_FLOOR = -0.05
"""A schedule keeps the baseline's success when the lower 95 % bound of its paired difference
to the baseline is at least this (-5 points)."""


def schedule_steps(summary: dict, mode: str) -> float:
    """Mean denoiser calls per request of a mode (static-N: N; the baseline: K)."""
    return summary["modes"][mode]["mean_steps"]


def kept_success(summary: dict, mode: str) -> bool:
    if mode == "baseline":
        return True
    diff = summary["modes"][mode].get("success_diff_vs_baseline")
    return diff is not None and diff["ci95"][0] >= KEPT_SUCCESS_FLOOR


def fastest_kept(summary: dict) -> dict[str, str | None]:
    """The fewest-steps static and adaptive modes below the baseline's K that keep its success (None: none does)."""
    found: dict[str, str | None] = {"static": None, "adaptive": None}
    k = summary["modes"]["baseline"]["mean_steps"] if "baseline" in summary["modes"] else float("inf")
    for mode in summary["modes"]:
        kind = "adaptive" if is_adaptive(mode) else "static" if parse_mode(mode).kind != "fixed" else None
        # a schedule at K steps or more is the baseline again, not a faster one
        if kind is None or schedule_steps(summary, mode) >= k or not kept_success(summary, mode):
            continue
        best = found[kind]
        if best is None or schedule_steps(summary, mode) < schedule_steps(summary, best):
            found[kind] = mode
    return found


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
            f"| {kind} | {mode} | {m['mean_steps']:.1f} | {_pct(m['success_rate'])} | "
            f"{100 * d['mean']:+.1f} ({100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}) | {_x(m['speedup'])} |"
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
        rows.append(
            f"| {mode} | {steps:.2f} | {_pct(summary['modes'][mode]['success_rate'])} | {static} | "
            f"{_pct(summary['modes'][static]['success_rate'])} | {100 * d['mean']:+.1f} ({100 * lo:+.1f}, "
            f"{100 * hi:+.1f}) | {verdict} | {'-' if curve is None else _pct(curve)} |"
        )
    if rows:
        out += [
            "",
            "Each adaptive mode against the static schedule with the most steps that is still no more than its mean "
            "(the adaptive mode spends at least as much, so this comparison leans its way), and the static curve "
            "interpolated linearly to the adaptive mode's own mean steps (a reference, not a paired figure):\n",
            "| adaptive mode | mean steps | success % | static | success % | paired Δ (95 % CI) | verdict "
            "| static curve at its mean steps, % |",
            "|---|---|---|---|---|---|---|---|",
            *rows,
        ]
    return "\n".join(out) + "\n"


def static_curve_at(summary: dict, statics: list[str], steps: float) -> float | None:
    """The static schedules' success, interpolated linearly in steps to ``steps`` (None outside the curve)."""
    points = sorted((schedule_steps(summary, m), summary["modes"][m]["success_rate"]) for m in statics)
    if "baseline" in summary["modes"]:
        points = sorted({*points, (schedule_steps(summary, "baseline"), summary["modes"]["baseline"]["success_rate"])})
    for (x0, y0), (x1, y1) in zip(points, points[1:], strict=False):
        if x0 <= steps <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (steps - x0) / (x1 - x0)
    return None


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
                f"{mode}: {m['mean_steps']:.1f} steps, {_pct(m['success_rate'])} % (Δ ≥ {lo:+.1f}), {_x(m['speedup'])}"
            )
        base = summary["modes"]["baseline"]
        rows.append(
            f"| {run_label(summary)}, {summary['sampler']} K={summary['base_steps']} (`{name}`) | "
            f"{summary['episodes']} | {_pct(base['success_rate'])} | {cells[0]} | {cells[1]} |"
        )
    if not rows:
        return ""
    return (
        "| run | paired episodes | baseline success % | fastest static that keeps success | "
        "fastest adaptive that keeps success |\n|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )


def plot_knee(summary: dict, path: Path) -> Path:
    """Success against mean denoiser calls per request: the static curve and the adaptive points, 95 % intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    static = []
    for mode, m in summary["modes"].items():
        x, y = m["mean_steps"], 100 * m["success_rate"]
        lo, hi = (100 * v for v in m["success_ci95"])
        if is_adaptive(mode):
            ax.errorbar(x, y, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="o", capsize=3, label=mode)
        else:
            static.append((x, y, lo, hi))
    static.sort()
    if static:
        xs, ys = [s[0] for s in static], [s[1] for s in static]
        ax.fill_between(xs, [s[2] for s in static], [s[3] for s in static], color="gray", alpha=0.2)
        ax.plot(xs, ys, "s--", color="gray", label="static N (and the baseline K)")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("mean denoiser calls per request")
    ax.set_ylabel("success %")
    ax.set_title(
        f"{run_label(summary)}, {summary['sampler']} K={summary['base_steps']}, {summary['episodes']} episodes"
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def report(args: ReportArgs) -> Path:
    """Write OUT/report.md and the plots; fill the README's headline block and the document's full block."""
    missing = [str(d) for d in args.dirs if not Path(d).is_dir()]
    if missing:
        raise UsageError(f"not a folder: {', '.join(missing)}")
    finished = [Path(d) for d in args.dirs if (Path(d) / SUMMARY_FILE).exists()]
    unfinished = [Path(d) for d in args.dirs if not (Path(d) / SUMMARY_FILE).exists()]
    if not finished:
        raise UsageError(f"none of {[str(d) for d in args.dirs]} holds a {SUMMARY_FILE} (finished evaluation)")
    runs = [load_run(d) for d in finished]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = [s for s, _ in runs]
    headline = []
    if unfinished:
        print(f"skipping unfinished evaluations (no {SUMMARY_FILE}): {', '.join(map(str, unfinished))}")
        headline.append(
            "Not finished yet (rerun the command that started them to resume): "
            + ", ".join(f"`{d}` ({count_lines(d)} episode lines)" for d in unfinished)
            + "\n"
        )
    # one table per sampler and K: the baseline row names a single K
    for sampler, k in dict.fromkeys((s["sampler"], s["base_steps"]) for s in summaries):
        table = main_table([s for s in summaries if (s["sampler"], s["base_steps"]) == (sampler, k)], args.mode)
        if table:
            headline.append(f"## Success and speedup ({sampler}, K={k})\n\n{table}")
    names = run_names(finished)
    for sampler, title in (("dpm", "an RDT-style transformer"), ("euler", "a flow-matching policy")):
        beside = paper_table(runs, names, sampler)
        if beside:
            headline.append(f"## Beside the paper: {title} ({sampler})\n\n{beside}")
    knee = knee_headline(runs, names)
    if knee:
        headline.append(
            "## Below the knee: the fastest schedule that keeps the baseline's success\n\n"
            f"Kept: the lower 95 % bound of the paired success difference to the baseline is at least "
            f"{100 * KEPT_SUCCESS_FLOOR:+.0f} points.\n\n{knee}"
        )
    against_static = static_table(runs, names)
    if against_static:
        headline.append(f"## Against the static schedule of the same mean budget\n\n{against_static}")
    old = [f"`{name}`" for (summary, _), name in zip(runs, names, strict=True) if summary.get("rollout", 1) == 1]
    if old:
        headline.append(
            "Made with rollout 1 (one env reused across episodes, whose physics carried state between them): "
            + ", ".join(old)
            + ".\n"
        )
    per_run = ["## Per run\n"]
    for (summary, lines), folder, stem in zip(runs, finished, names, strict=True):
        # the stem names the plots too: unique per run, so two runs of one task and sampler keep apart
        per_run.append(ablation_table(summary, stem))
        verdicts = static_verdicts(summary, lines)
        if verdicts:
            per_run.append(verdicts)
        knee = knee_table(summary, lines, stem)
        if knee:
            per_run.append(knee)
            per_run.append(f"![success vs steps]({plot_knee(summary, out / f'knee_{stem}.png').name})\n")
        per_run.append(_provenance(summary))
        plane = plot_success_latency(summary, out / f"success_latency_{stem}.png")
        per_run.append(f"![success vs latency]({plane.name})\n")
        # the episode trace of --mode, or of the run's first adaptive mode where it lacks that one
        adaptive = [m for m in summary["modes"] if is_adaptive(m)]
        shown = args.mode if args.mode in summary["modes"] else (adaptive[0] if adaptive else None)
        if any(x["mode"] == shown and x["episode"] == args.episode for x in lines):
            fig = plot_episode(lines, shown, args.episode, out / f"fig3_{stem}.png", f"{run_label(summary)}, {shown}")
            per_run.append(f"![episode trace]({fig.name})\n")
        per_run.append(f"_source: `{folder}`_\n")
    path = out / "report.md"
    path.write_text("\n".join(["# FASA evaluation report\n", *headline, *per_run]))
    print(path.read_text())
    if args.readme is not None:
        write_block(Path(args.readme), "\n".join(headline), out, heading="#### ", block=args.block)
    if args.doc is not None:
        write_block(Path(args.doc), "\n".join([*headline, *per_run]), out, heading="### ", block=args.block)
    return path


BEGIN, END = "<!-- fasa report: begin -->", "<!-- fasa report: end -->"


def markers(block: str | None = None) -> tuple[str, str]:
    """The begin and end lines of the report block ``block`` (None: the main one, BEGIN and END)."""
    if block is None:
        return BEGIN, END
    return f"<!-- fasa report {block}: begin -->", f"<!-- fasa report {block}: end -->"


def _provenance(summary: dict) -> str:
    extras = [f"machine: {summary['machine']}"] if summary.get("machine") else []
    if summary.get("workers"):
        extras.append(f"{summary['workers']} worker(s)")
    extras.append(f"U-Net {summary.get('unet', 'eager')}")
    rollout = summary.get("rollout", 1)
    extras.append(f"rollout {rollout}" + (" (history-dependent: env reused across episodes)" if rollout == 1 else ""))
    return "_" + ", ".join(extras) + "_\n"


def write_block(document: Path, body: str, out: Path, heading: str = "#### ", block: str | None = None) -> None:
    """Replace the text between the report markers of ``document``; image links follow the move.

    The report's ``## `` headings become ``heading``, so the block nests under the document's own.
    """
    import os

    text = check_block(document, block)
    begin, end = markers(block)
    prefix = Path(os.path.relpath(out, document.parent)).as_posix()
    for name in sorted({p.name for p in out.glob("*.png")}):
        body = body.replace(f"]({name})", f"]({prefix}/{name})")
    body = body.replace("## ", heading)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    tmp = document.with_name(document.name + ".tmp")
    tmp.write_text(f"{head}{begin}\n{body.strip()}\n{end}{tail}")
    os.replace(tmp, document)  # a kill mid-write never leaves the README half-written


def check_block(document: Path, block: str | None = None) -> str:
    """The text of ``document``, which must hold the report markers (checked before any run is read)."""
    begin, end = markers(block)
    if not document.is_file():
        raise UsageError(f"{document}: file not found (it needs a '{begin}' ... '{end}' block to fill)")
    text = document.read_text()
    if begin not in text or end not in text:
        raise UsageError(f"{document} has no '{begin}' ... '{end}' block to fill")
    return text
