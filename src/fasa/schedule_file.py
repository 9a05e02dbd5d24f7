"""The schedule file: what `fasa tune` chose for one policy, read by every entry point.

``schedule.json`` holds the chosen mode and its resolved :class:`~fasa.config.FASAConfig`, the
sampler and K it was tuned on, the identity of the policy's weights and the evidence. `fasa eval
--schedule`, `fasa serve --schedule`, :meth:`fasa.runtime.FASARuntime.from_schedule` and the
LeRobot adapter's ``wrap(policy, schedule=path)`` all read it through :func:`read_schedule`, and
each refuses a schedule tuned for other weights (:func:`check_weights`) unless forced.

The weights' identity is :func:`tensors_sha256`: SHA-256 over the tensors in name order (name,
shape, and the values as little-endian float16 for floating tensors, raw bytes otherwise). The
same number comes from a checkpoint's ``model.safetensors`` (read with safetensors' numpy loader,
no pickle) and from the loaded torch module's ``state_dict`` (fasa stores fp16 and widens to fp32
on load; the float16 view makes both agree). Torch is imported only for a module.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fasa.config import FASAConfig
from fasa.errors import UsageError

FORMAT_VERSION = 1
"""``fasa_schedule`` in the file: the layout's version."""
SCHEDULE_FILE = "schedule.json"
WEIGHTS_FILE = "model.safetensors"


def tensors_sha256(tensors: Mapping[str, Any]) -> str:
    """The identity of a set of named arrays (numpy arrays, or anything ``np.asarray`` takes)."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        array = np.asarray(tensors[name])
        if array.dtype.kind == "f":
            array = array.astype("<f2")
        elif array.dtype.kind == "b":
            array = array.astype(np.uint8)
        else:
            array = array.astype(array.dtype.newbyteorder("<"))
        digest.update(name.encode())
        digest.update(json.dumps(list(array.shape)).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def folder_sha256(folder: str | Path) -> str:
    """The weights' identity of a checkpoint folder (its model.safetensors), or a UsageError naming the file."""
    path = Path(folder)
    path = path / WEIGHTS_FILE if path.is_dir() else path
    if not path.is_file():
        raise UsageError(f"{path}: no weights file to identify the policy by")
    try:
        from safetensors.numpy import load_file

        return tensors_sha256(load_file(str(path)))
    except (OSError, ValueError, TypeError) as error:
        raise UsageError(f"{path}: not a readable safetensors file ({error})") from None
    except Exception as error:  # safetensors' own error type varies across versions
        raise UsageError(f"{path}: not a readable safetensors file ({type(error).__name__}: {error})") from None


def module_sha256(module: Any) -> str:
    """The weights' identity of a torch module (its ``state_dict``)."""
    import torch

    state = module.state_dict()
    arrays = {}
    for name, value in state.items():
        value = value.detach().cpu()
        arrays[name] = (value.to(torch.float16) if value.is_floating_point() else value).numpy()
    return tensors_sha256(arrays)


@dataclass(frozen=True)
class Schedule:
    """A schedule file, checked."""

    path: Path
    mode: str
    """The tuned mode's name (static-N, or an adaptive one with its options)."""
    config: FASAConfig
    sampler: str
    base_steps: int
    weights_sha256: str
    policy: str
    """Where the tuned policy was (for messages; the hash is what is checked)."""
    data: dict
    """The whole file (evidence, candidates, provenance)."""

    @property
    def confirmed(self) -> bool:
        """Whether `fasa tune` confirmed it on fresh seeds (:mod:`fasa.tuning.confirmation`); a schedule from before
        tunes ended with a confirmation, or one written by hand, is not."""
        confirmation = self.data.get("confirmation")
        return isinstance(confirmation, dict) and confirmation.get("confirmed") is True


def _field(data: dict, path: Path, name: str, kind: type | tuple[type, ...], what: str) -> Any:
    if name not in data:
        raise UsageError(f"{path}: field {name!r} is missing ({what})")
    value = data[name]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise UsageError(f"{path}: field {name!r} must be {what}, got {value!r}")
    return value


def read_schedule(path: str | Path) -> Schedule:
    """Read and check a schedule file; a malformed one is a one-line UsageError naming the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{path}: schedule file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise UsageError(f"{path}: not a readable JSON schedule ({error})") from None
    if not isinstance(data, dict):
        raise UsageError(f"{path}: a schedule file is a JSON object, got {type(data).__name__}")
    version = _field(data, path, "fasa_schedule", int, f"the format version {FORMAT_VERSION}")
    if version != FORMAT_VERSION:
        raise UsageError(f"{path}: field 'fasa_schedule' is {version}; this fasa reads version {FORMAT_VERSION}")
    mode = _field(data, path, "mode", str, "a mode name")
    sampler = _field(data, path, "sampler", str, "a sampler name")
    base_steps = _field(data, path, "base_steps", int, "K, an integer >= 1")
    if base_steps < 1:
        raise UsageError(f"{path}: field 'base_steps' must be >= 1, got {base_steps}")
    fields = _field(data, path, "config", dict, "a FASAConfig object")
    try:
        config = FASAConfig.from_dict(fields)
    except (TypeError, ValueError) as error:
        raise UsageError(f"{path}: field 'config' is not a valid FASAConfig ({error})") from None
    if config.base_steps != base_steps:
        raise UsageError(f"{path}: field 'config' has base_steps {config.base_steps}, the file's K is {base_steps}")
    policy = _field(data, path, "policy", dict, "an object with weights_sha256")
    digest = policy.get("weights_sha256")
    if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise UsageError(f"{path}: field 'policy.weights_sha256' must be 64 hex digits, got {digest!r}")
    return Schedule(path, mode, config, sampler, base_steps, digest, str(policy.get("path", "?")), data)


def check_weights(schedule: Schedule, digest: str, label: str, force: bool = False) -> None:
    """Refuse a schedule tuned for other weights (one line naming both), unless ``force``."""
    if digest == schedule.weights_sha256 or force:
        return
    raise UsageError(
        f"{schedule.path} was tuned for the weights of {schedule.policy} (sha256 {schedule.weights_sha256[:12]}), "
        f"not {label} (sha256 {digest[:12]}); tune this policy, or pass --force (force=True) to run it anyway"
    )


def check_sampling(schedule: Schedule, sampler: str, base_steps: int) -> None:
    """Refuse to run a schedule on another sampler or K than it was tuned on (one line naming both)."""
    if (sampler, base_steps) != (schedule.sampler, schedule.base_steps):
        raise UsageError(
            f"{schedule.path} was tuned on {schedule.sampler} K={schedule.base_steps}, "
            f"not {sampler} K={base_steps}; leave --sampler and --base-steps out to use its own"
        )


def write_schedule(path: str | Path, data: dict) -> None:
    """Write a schedule file atomically (``data`` as :func:`fasa.eval.tune_results.results` builds it)."""
    from fasa.io import write_json_atomic

    write_json_atomic(Path(path), data)


__all__ = [
    "FORMAT_VERSION",
    "SCHEDULE_FILE",
    "Schedule",
    "check_sampling",
    "check_weights",
    "folder_sha256",
    "module_sha256",
    "read_schedule",
    "tensors_sha256",
    "write_schedule",
]
