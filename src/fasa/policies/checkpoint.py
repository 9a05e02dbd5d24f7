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
from torch import nn

from fasa.errors import CheckpointError
from fasa.io import write_json_atomic

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"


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


def save_module(directory: Path, module: nn.Module, config: dict, half: bool = True) -> None:
    """A module's state_dict as ``model.safetensors`` (fp16 floats by default: half the size) and ``config``."""
    tensors = {k: (v.half() if half and v.is_floating_point() else v) for k, v in module.state_dict().items()}
    save_checkpoint(directory, tensors, config)


def load_into(module: nn.Module, tensors: dict[str, torch.Tensor], path: Path) -> None:
    """Load checkpoint ``tensors`` into ``module`` (floats widened to float32), or raise
    :class:`CheckpointError` naming ``path`` where names or shapes do not fit the module."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = sorted(k for k in set(expected) & set(tensors) if expected[k].shape != tensors[k].shape)
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: weights do not match the config "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shape {wrong[:3]})"
        )
    module.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in tensors.items()})


def keep_key_names(module: nn.Module, names: dict[str, str]) -> None:
    """Make ``module``'s state_dict use the names of an older layout, and load from them.

    ``names`` maps a prefix of the module's own key names to the stored one (``"normalizer."``
    -> ``"obs_"`` stores ``normalizer.mean`` as ``obs_mean``), so a module can be reorganized
    while the checkpoints already written (and the training states of runs in progress) load
    as they are. The longest matching prefix wins.
    """
    ordered = sorted(names.items(), key=lambda item: -len(item[0]))
    inverse = sorted(((stored, own) for own, stored in names.items()), key=lambda item: -len(item[0]))

    def rename(state: dict, prefix: str, table: list[tuple[str, str]]) -> None:
        items = list(state.items())
        state.clear()
        for key, value in items:
            local = key[len(prefix) :] if key.startswith(prefix) else None
            if local is not None:
                match = next(((old, new) for old, new in table if local.startswith(old)), None)
                if match is not None:
                    key = prefix + match[1] + local[len(match[0]) :]
            state[key] = value

    def on_save(module: nn.Module, state: dict, prefix: str, local_metadata: dict) -> None:
        rename(state, prefix, ordered)

    def on_load(module: nn.Module, state: dict, prefix: str, *args) -> None:
        rename(state, prefix, inverse)

    module.register_state_dict_post_hook(on_save)
    module.register_load_state_dict_pre_hook(on_load)
