"""`fasa report DIR...`: the report assembled from its tables and plots, and written.

Reads the ``summary.json`` and ``episodes.jsonl`` that `fasa eval` writes; writes
``report.md``, ``fig3_<run folder>.png`` (one episode's steps, bounds and signals),
``success_latency_<run folder>.png`` (every mode on the success-latency plane, static budgets as
a curve) and, for runs with a static curve, ``knee_<run folder>.png`` into OUT; with --readme and
--doc it fills those pages' marker blocks too.
"""

from __future__ import annotations

from pathlib import Path

from fasa.errors import UsageError
from fasa.modes import is_adaptive
from fasa.reporting.args import ReportArgs
from fasa.reporting.knee import KEPT_SUCCESS_FLOOR
from fasa.reporting.labels import run_label, run_names
from fasa.reporting.pages import write_block
from fasa.reporting.paper import paper_rows
from fasa.reporting.plots import plot_episode, plot_knee, plot_success_latency
from fasa.reporting.tables import (
    ablation_table,
    knee_headline,
    knee_table,
    main_table,
    paper_table,
    provenance,
    static_table,
    static_verdicts,
)
from fasa.results_io import SUMMARY_FILE, count_lines, load_run


def _headline(runs: list[tuple[dict, list[dict]]], names: list[str], unfinished: list[Path], mode: str) -> list[str]:
    """The sections the README carries: success and speedup, beside the paper, below the knee, against static."""
    summaries = [s for s, _ in runs]
    headline = []
    if unfinished:
        headline.append(
            "Not finished yet (rerun the command that started them to resume): "
            + ", ".join(f"`{d}` ({count_lines(d)} episode lines)" for d in unfinished)
            + "\n"
        )
    # one table per sampler and K: the baseline row names a single K
    for sampler, k in dict.fromkeys((s["sampler"], s["base_steps"]) for s in summaries):
        table = main_table([s for s in summaries if (s["sampler"], s["base_steps"]) == (sampler, k)], mode)
        if table:
            headline.append(f"## Success and speedup ({sampler}, K={k})\n\n{table}")
    for sampler, row in paper_rows().items():
        beside = paper_table(runs, names, sampler)
        if beside:
            headline.append(f"## Beside the paper: {row.title} ({sampler})\n\n{beside}")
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
    return headline


def _per_run(runs: list[tuple[dict, list[dict]]], folders: list[Path], names: list[str], args: ReportArgs) -> list[str]:
    """Every run's own section: its table, verdicts, knee table, provenance and plots (drawn into OUT)."""
    out = Path(args.out)
    per_run = ["## Per run\n"]
    for (summary, lines), folder, stem in zip(runs, folders, names, strict=True):
        # the stem names the plots too: unique per run, so two runs of one task and sampler keep apart
        per_run.append(ablation_table(summary, stem))
        verdicts = static_verdicts(summary, lines)
        if verdicts:
            per_run.append(verdicts)
        knee = knee_table(summary, lines, stem)
        if knee:
            per_run.append(knee)
            per_run.append(f"![success vs steps]({plot_knee(summary, out / f'knee_{stem}.png').name})\n")
        per_run.append(provenance(summary))
        plane = plot_success_latency(summary, out / f"success_latency_{stem}.png")
        per_run.append(f"![success vs latency]({plane.name})\n")
        # the episode trace of --mode, or of the run's first adaptive mode where it lacks that one
        adaptive = [m for m in summary["modes"] if is_adaptive(m)]
        shown = args.mode if args.mode in summary["modes"] else (adaptive[0] if adaptive else None)
        if any(x["mode"] == shown and x["episode"] == args.episode for x in lines):
            fig = plot_episode(lines, shown, args.episode, out / f"fig3_{stem}.png", f"{run_label(summary)}, {shown}")
            per_run.append(f"![episode trace]({fig.name})\n")
        per_run.append(f"_source: `{folder}`_\n")
    return per_run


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
    if unfinished:
        print(f"skipping unfinished evaluations (no {SUMMARY_FILE}): {', '.join(map(str, unfinished))}")
    names = run_names(finished)
    headline = _headline(runs, names, unfinished, args.mode)
    per_run = _per_run(runs, finished, names, args)
    path = out / "report.md"
    path.write_text("\n".join(["# FASA evaluation report\n", *headline, *per_run]))
    print(path.read_text())
    if args.readme is not None:
        write_block(Path(args.readme), "\n".join(headline), out, heading="#### ", block=args.block)
    if args.doc is not None:
        write_block(Path(args.doc), "\n".join([*headline, *per_run]), out, heading="### ", block=args.block)
    return path
