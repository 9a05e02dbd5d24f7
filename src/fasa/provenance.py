"""Where a result came from: the code (git commit, fasa version) and the machine (no torch)."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def git_commit(where: Path | None = None) -> str | None:
    """The commit of the checkout holding fasa's source, ``+dirty`` when it has changes; None outside git."""
    where = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}+dirty" if dirty else commit


def cpu_model() -> str:
    try:
        for row in Path("/proc/cpuinfo").read_text().splitlines():
            if row.startswith("model name"):
                return row.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def machine() -> str:
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} cores"


def provenance() -> dict:
    """What run.json records of the code and machine a run was made with."""
    from fasa import __version__

    return {
        "fasa_version": __version__,
        "git_commit": git_commit(),
        "machine": machine(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
    }


__all__ = ["cpu_model", "git_commit", "machine", "provenance"]
