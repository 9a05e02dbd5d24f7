"""A run folder's files: ``run.json`` (what was asked, with what code, on what machine),
``episodes.jsonl`` (one line per finished episode, appended as it finishes) and
``summary.json`` (written once the run is complete). JSON files are written atomically. Reading finished
runs needs none of this: :mod:`fasa.results_io`."""

from __future__ import annotations

import fcntl
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from fasa.errors import UsageError
from fasa.eval.rollout import ROLLOUT_VERSION
from fasa.io import drop_torn_tail, read_json_lines, write_json_atomic
from fasa.provenance import provenance
from fasa.results_io import (
    ENGINE_KEY,
    EPISODES_FILE,
    RUN_FILE,
    SUMMARY_FILE,
    count_lines,
    load_run,
    recorded_engine,
)

LOCK_FILE = ".writer.lock"
"""Held (flock) by the one process writing a run folder: two writers would append every episode twice."""

REQUEST_KEYS = (
    "task",
    "policy",
    "sampler",
    "base_steps",
    "episodes",
    "seed",
    "modes",
    "max_episode_steps",
    "policy_format",
    "device",
    "delay",
    "execution",
)
"""The run.json fields a resumed run must repeat exactly (``device`` is absent for a CPU run; ``delay`` and
``execution`` for a run at today's timing, D = 0)."""


@dataclass
class RunFolder:
    path: Path
    run: dict
    """run.json as written (the request, the denoiser's engine, the rollout version, provenance)."""
    lines: list[dict]
    """The episodes finished so far."""
    lock: IO | None = field(default=None, repr=False)
    """The open lock file while this process is the folder's writer."""

    def release(self) -> None:
        """Let another process write the folder (also happens when this process ends)."""
        if self.lock is not None:
            self.lock.close()
            self.lock = None

    @property
    def episodes_path(self) -> Path:
        return self.path / EPISODES_FILE

    @property
    def finished(self) -> bool:
        return (self.path / SUMMARY_FILE).exists()

    def write_summary(self, summary: dict) -> None:
        write_json_atomic(self.path / SUMMARY_FILE, summary)


def open_run(path: Path, request: dict, trace: bool | str | None, weights: str | None = None) -> RunFolder:
    """Start a run folder, or reopen one for the same request to resume it.

    A folder holding another request, another rollout version, (when ``trace`` is given) the
    other denoiser form, or (when both are known) other weights than ``weights`` (a
    :func:`fasa.io.weights_digest`) is refused: resuming it would mix episodes that are not comparable.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    # a finished folder is only read (it may be a read-only copy); any other has one writer at a time
    lock = None if (path / SUMMARY_FILE).exists() else _take_writer_lock(path)
    try:
        return _open_locked(path, request, trace, lock, weights)
    except BaseException:
        if lock is not None:
            lock.close()
        raise


def _take_writer_lock(path: Path) -> IO:
    """The folder's writer lock, or a UsageError naming the process that holds it (an advisory flock:
    it keeps apart the processes of one machine, on a filesystem that supports it)."""
    lock = (path / LOCK_FILE).open("a+")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().strip() or "another process"
        lock.close()
        raise UsageError(f"{path} is being written by {holder}; wait for it or choose another --out") from None
    except OSError as error:
        lock.close()
        raise UsageError(
            f"{path}: cannot lock {LOCK_FILE} ({error.strerror}); choose an --out on a local disk"
        ) from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"fasa eval (pid {os.getpid()})\n")
    lock.flush()
    return lock


def _open_locked(
    path: Path, request: dict, trace: bool | str | None, lock: IO | None, weights: str | None
) -> RunFolder:
    run_path = path / RUN_FILE
    if run_path.exists():
        run = json.loads(run_path.read_text())
        changed = [key for key in REQUEST_KEYS if run.get(key) != request.get(key)]
        if changed:
            details = ", ".join(f"{key} {run.get(key)!r} there, {request.get(key)!r} now" for key in changed)
            raise UsageError(f"{path} holds a different evaluation ({details}); choose another --out")
        recorded = run.get("weights")  # runs from before the field name no weights
        if recorded is not None and weights is not None and recorded != weights and not (path / SUMMARY_FILE).exists():
            raise UsageError(
                f"{path} was measured with the weights {recorded}; {request.get('policy')} holds {weights} now "
                "(resuming would mix two policies: choose another --out)"
            )
        if not (path / SUMMARY_FILE).exists():
            rollout = run.get("rollout", 1)  # runs from before the field used the history-dependent rollout
            if rollout != ROLLOUT_VERSION:
                raise UsageError(
                    f"{path} was made with rollout {rollout}; this fasa rolls out with version {ROLLOUT_VERSION} "
                    "and resuming would mix the two (choose another --out)"
                )
            ran_on = recorded_engine(run, "eager")  # runs from before the option ran eagerly
            engine = ("traced" if trace else "eager") if isinstance(trace, bool) else trace
            if engine is not None and engine != ran_on:
                raise UsageError(
                    f"{path} was measured with the engine {ran_on}; resuming it "
                    f"{engine} would mix latencies (leave --trace and --engine out to resume)"
                )
        resuming = not (path / SUMMARY_FILE).exists()
    else:
        engine = ("traced" if trace else "eager") if isinstance(trace, bool) else trace
        # what computes the denoiser calls; a folder written before the rename keeps its "unet" as it was
        run = {**request, ENGINE_KEY: engine or "traced", "rollout": ROLLOUT_VERSION}
        if weights is not None:
            run["weights"] = weights
        run |= provenance()
        write_json_atomic(run_path, run)
        resuming = False
    lines, torn = read_json_lines(path / EPISODES_FILE)  # a damaged file stops here, before anything is written
    if torn:
        drop_torn_tail(path / EPISODES_FILE, lines)
    if resuming:  # the code and machine of every resume, beside those the run was started with
        run = {**run, "resumes": [*run.get("resumes", []), provenance()]}
        write_json_atomic(run_path, run)
    return RunFolder(path, run, lines, lock)


__all__ = [
    "EPISODES_FILE",
    "LOCK_FILE",
    "RUN_FILE",
    "SUMMARY_FILE",
    "RunFolder",
    "count_lines",
    "load_run",
    "open_run",
]
