"""Where the shipped policies are found, from an editable checkout or an installed package alike.

A policy named by task is looked up, in order, under ``$FASA_CHECKPOINTS``, under
``./checkpoints`` (the working directory: a clone of this repository), and under the
``checkpoints/`` folder of the source checkout this package was imported from (an editable
install). The first folder holding the policy's ``model.safetensors`` wins.
"""

from __future__ import annotations

import os
from pathlib import Path

from fasa.errors import UsageError

WEIGHTS = "model.safetensors"


def checkout_root() -> Path | None:
    """The repository this package was imported from (an editable install), or None (an installed copy)."""
    source = Path(__file__).resolve().parent
    # src/fasa/paths.py of a checkout: the repository root is two folders above the package
    if source.parent.name == "src" and (source.parent.parent / "pyproject.toml").exists():
        return source.parent.parent
    return None


def checkpoint_roots() -> list[Path]:
    roots = []
    if os.environ.get("FASA_CHECKPOINTS"):
        roots.append(Path(os.environ["FASA_CHECKPOINTS"]))
    roots.append(Path("checkpoints"))
    if checkout_root() is not None:
        roots.append(checkout_root() / "checkpoints")
    return roots


def find_policy(name: str) -> Path | None:
    """The folder of the shipped policy ``name`` (a task, or a task with a suffix such as -rgb64), or None."""
    for root in checkpoint_roots():
        if (root / name / WEIGHTS).is_file():
            return root / name
    return None


def default_policy_dir(name: str) -> Path:
    """:func:`find_policy`, or a path whose absence the caller reports (naming where it looked)."""
    found = find_policy(name)
    return found if found is not None else Path("checkpoints") / name


def find_result(relative: str) -> Path | None:
    """A committed result folder (``results/RELATIVE`` holding a summary.json) under ./results or the checkout's."""
    roots = [Path("results")] + ([checkout_root() / "results"] if checkout_root() is not None else [])
    for root in roots:
        if (root / relative / "summary.json").is_file():
            return root / relative
    return None


def require_policy(folder: Path, looked: str | None = None) -> Path:
    """``folder`` if it holds a checkpoint (weights and config.json); else a UsageError naming where it looked."""
    folder = Path(folder)
    if not (folder / WEIGHTS).is_file() or not (folder / "config.json").is_file():
        raise UsageError(f"no policy checkpoint ({WEIGHTS} + config.json) at {looked or folder}")
    return folder


def where_looked(name: str) -> str:
    return ", ".join(str(root / name) for root in checkpoint_roots())


__all__ = [
    "checkout_root",
    "checkpoint_roots",
    "default_policy_dir",
    "find_policy",
    "find_result",
    "require_policy",
    "where_looked",
]
