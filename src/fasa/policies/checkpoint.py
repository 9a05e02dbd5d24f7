"""Checkpoints without pickle: safetensors for tensors, JSON for everything else.

A checkpoint is a directory holding ``model.safetensors`` and ``config.json`` (and, for
shipped policies, ``manifest.json``). Every failure to read one raises
:class:`CheckpointError` naming the file, never a traceback from inside torch.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, foreign or inconsistent."""


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON to a temporary file first, so a kill never leaves a half-written file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def save_tensors_atomic(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    from safetensors.torch import save_file

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def read_json(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, RuntimeError, ValueError) as error:
        raise CheckpointError(f"{path}: not a readable safetensors file ({error})") from None


def save_checkpoint(directory: Path, tensors: dict[str, torch.Tensor], config: dict) -> None:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_tensors_atomic(directory / WEIGHTS_FILE, tensors, metadata={"format": "fasa"})
    write_json_atomic(directory / CONFIG_FILE, config)


def load_checkpoint(directory: Path) -> tuple[dict[str, torch.Tensor], dict]:
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: not a checkpoint directory (expected {WEIGHTS_FILE} and {CONFIG_FILE})")
    config = read_json(directory / CONFIG_FILE)
    return load_tensors(directory / WEIGHTS_FILE), config
