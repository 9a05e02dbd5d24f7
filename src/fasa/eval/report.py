"""Moved to :mod:`fasa.reporting`; this module re-exports its names so old imports keep working."""

from fasa.reporting.args import ReportArgs
from fasa.reporting.build import report
from fasa.reporting.knee import KEPT_SUCCESS_FLOOR, fastest_kept, kept_success, schedule_steps, static_curve_at
from fasa.reporting.labels import run_label, run_names
from fasa.reporting.pages import BEGIN, END, check_block, markers, write_block
from fasa.reporting.paper import PaperRow, load_paper_rows, paper_rows
from fasa.reporting.plots import plot_episode, plot_knee, plot_success_latency
from fasa.reporting.tables import (
    StaticComparison,
    ablation_table,
    knee_headline,
    knee_table,
    main_table,
    paper_table,
    static_comparisons,
    static_table,
    static_verdicts,
)

__all__ = [
    "BEGIN",
    "END",
    "KEPT_SUCCESS_FLOOR",
    "PaperRow",
    "ReportArgs",
    "StaticComparison",
    "ablation_table",
    "check_block",
    "fastest_kept",
    "kept_success",
    "knee_headline",
    "knee_table",
    "load_paper_rows",
    "main_table",
    "markers",
    "paper_rows",
    "paper_table",
    "plot_episode",
    "plot_knee",
    "plot_success_latency",
    "report",
    "run_label",
    "run_names",
    "schedule_steps",
    "static_comparisons",
    "static_curve_at",
    "static_table",
    "static_verdicts",
    "write_block",
]
