"""The names ``--engine`` and ``--device`` take, checked without importing torch (the light commands stay light)."""

from __future__ import annotations

ENGINES = ("eager", "traced", "onnxruntime", "openvino", "auto")
"""The names ``--engine`` takes (see :mod:`fasa.sampling.engines`)."""
DEFAULT_ENGINE = "traced"
"""What the commands use without ``--engine``: the same actions, bit for bit, as every committed run."""
DEVICES = ("cpu", "cuda")


class EngineError(RuntimeError):
    """An engine or device cannot be had (the message says which and why)."""


def check_engine(name: str) -> str:
    if name not in ENGINES:
        raise EngineError(f"--engine must be one of {ENGINES}, got {name!r}")
    return name


def check_device(device: str) -> str:
    """``device`` if this machine has it; a one-line EngineError otherwise."""
    if device not in DEVICES:
        raise EngineError(f"--device must be one of {DEVICES}, got {device!r}")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise EngineError(
                "--device cuda: torch sees no CUDA GPU on this machine (torch.cuda.is_available() is False)"
            )
    return device


def check_options(engine: str | None, device: str = "cpu") -> None:
    """A command's ``--engine`` / ``--device`` pair, refused in one line (a UsageError) when it cannot run here."""
    from fasa.errors import UsageError

    try:
        if engine is not None:
            check_engine(engine)
        check_device(device)
    except EngineError as error:
        raise UsageError(str(error)) from None
    if engine == "openvino" and device != "cpu":
        raise UsageError(f"--engine openvino runs on the CPU only, got --device {device}")


__all__ = ["DEFAULT_ENGINE", "DEVICES", "ENGINES", "EngineError", "check_device", "check_engine", "check_options"]
