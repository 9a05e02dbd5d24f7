"""The names and number formats every table and plot of the report shares."""

from __future__ import annotations

from pathlib import Path


def run_label(summary: dict) -> str:
    """The task, marked when the policy sees camera frames (a state and an rgb run may share a task)."""
    observation = summary.get("observation", "state")
    return summary["task"] if observation == "state" else f"{summary['task']} ({observation})"


def run_names(folders: list[Path]) -> list[str]:
    """A name per run folder, unique within one report: the folder's name, with its parent's
    in front where two folders share a name (results/eval/X and results/knee/X)."""
    counts: dict[str, int] = {}
    for folder in folders:
        counts[folder.name] = counts.get(folder.name, 0) + 1
    return [f"{f.parent.name}-{f.name}" if counts[f.name] > 1 else f.name for f in folders]


def pct(value: float) -> str:
    """A rate in [0, 1] as a percentage with one decimal."""
    return f"{100 * value:.1f}"


def times(value: float | None) -> str:
    """A ratio as ``1.23x``; a missing (or zero) one as ``-``."""
    return f"{value:.2f}x" if value else "-"
