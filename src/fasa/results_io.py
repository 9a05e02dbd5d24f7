"""Reading a run folder's files (``run.json``, ``episodes.jsonl``, ``summary.json``): pure file I/O, no torch.

Below the harness (:mod:`fasa.eval.results` writes these files) so that the readers of finished runs,
the report and the tuning replays, need not import it.
"""

from __future__ import annotations

import json
from pathlib import Path

from fasa.errors import UsageError
from fasa.io import read_json_lines

EPISODES_FILE = "episodes.jsonl"
SUMMARY_FILE = "summary.json"
RUN_FILE = "run.json"

ENGINE_KEY = "engine"
"""The run.json and summary.json field naming what computed the denoiser calls (traced, eager, onnxruntime, ...)."""
OLD_ENGINE_KEY = "unet"
"""ENGINE_KEY's name in the files written before it was renamed (from when the denoiser was always a U-Net)."""


def recorded_engine(record: dict, default: str | None = None) -> str | None:
    """The engine a run.json or summary.json records, under either name; ``default`` where it names none."""
    return record.get(ENGINE_KEY, record.get(OLD_ENGINE_KEY, default))


def load_run(folder: Path) -> tuple[dict, list[dict]]:
    """A finished run's summary and episodes (for the report and the tests)."""
    folder = Path(folder)
    summary_path = folder / SUMMARY_FILE
    if not summary_path.exists():
        raise UsageError(f"{folder}: no {SUMMARY_FILE} (is the evaluation finished?)")
    lines, torn = read_json_lines(folder / EPISODES_FILE)
    if torn:
        raise UsageError(f"{folder / EPISODES_FILE}: the last line is torn, but the run has a summary")
    return json.loads(summary_path.read_text()), lines


def count_lines(folder: Path) -> int:
    """The episode lines a run folder holds so far (an unfinished run's progress)."""
    return len(read_json_lines(Path(folder) / EPISODES_FILE)[0])


__all__ = [
    "ENGINE_KEY",
    "EPISODES_FILE",
    "OLD_ENGINE_KEY",
    "RUN_FILE",
    "SUMMARY_FILE",
    "count_lines",
    "load_run",
    "recorded_engine",
]
