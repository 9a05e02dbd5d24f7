"""What every engine shares: the denoiser's signature, the Engine base and the torch engines (eager and
traced), and the helpers the exported engines use to check themselves against the torch module."""

from __future__ import annotations

import contextlib
import io
import logging
import re
import sys
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

CHECK_TOLERANCE = 1e-4
"""An exported graph's largest allowed difference from the torch module on the check input."""


@dataclass(frozen=True)
class DenoiserSignature:
    """What a denoiser takes: a (B, *sample_shape) sample, a (B,) timestep of ``timestep_dtype``
    (int64 for the DDPM objective, float32 for flow), a (B, cond_dim) condition."""

    sample_shape: tuple[int, int]
    cond_dim: int
    timestep_dtype: torch.dtype

    def example(self, batch: int = 1, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
        """Inputs of a batch of ``batch``: zeros, which is what a trace is made on."""
        return (
            torch.zeros(batch, *self.sample_shape, device=device),
            torch.zeros(batch, dtype=self.timestep_dtype, device=device),
            torch.zeros(batch, self.cond_dim, device=device),
        )

    def check_inputs(self, batch: int = 3, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
        """Fixed, non-trivial inputs (seeded) on which an exported graph is compared with the module."""
        generator = torch.Generator().manual_seed(25)
        sample = torch.randn(batch, *self.sample_shape, generator=generator)
        if self.timestep_dtype.is_floating_point:
            timestep = torch.rand(batch, generator=generator) * 1000
        else:
            timestep = torch.randint(0, 100, (batch,), generator=generator)
        condition = torch.randn(batch, self.cond_dim, generator=generator)
        return sample.to(device), timestep.to(self.timestep_dtype).to(device), condition.to(device)

    def batch_timestep(self, timestep: Any, batch: int, device: torch.device | str | None = None) -> torch.Tensor:
        """A sampler's timestep (0-d, (B,), or a number) as the (B,) tensor of the exported dtype."""
        t = torch.as_tensor(timestep, device=device).reshape(-1).to(self.timestep_dtype)
        return t.expand(batch) if t.numel() == 1 else t


def _say(line: str) -> None:
    # one line, to stderr: a fallback is news to the user, not an error
    print(f"fasa: {line}", file=sys.stderr, flush=True)


# -- the engines -------------------------------------------------------------------------


class Engine:
    """A denoiser call; subclasses compute it. ``name`` is the engine that actually runs."""

    name = "engine"
    fallback: str | None = None
    """Why the engine asked for is not the one running (None: it is)."""

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def describe(self) -> dict:
        """What runs, for a run's records."""
        return {"engine": self.name, **({"fallback": self.fallback} if self.fallback else {})}


class EagerEngine(Engine):
    """The torch module as it is."""

    name = "eager"

    def __init__(self, module: nn.Module) -> None:
        self.module = module

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        return self.module(sample, timestep, condition)


def freeze_module(module: nn.Module, example: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule | None:
    """``module`` traced on ``example`` and frozen, or None (with a warning) where TorchScript fails."""
    # torch marks TorchScript deprecated (its suggested torch.compile needs a C++ compiler
    # and a minute of compiling); the tracer's own warnings concern shapes fixed by design
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return torch.jit.freeze(torch.jit.trace(module.eval(), example, check_trace=False))
        except Exception as error:  # a torch without TorchScript: stay eager, say so
            warnings.warn(f"could not trace {type(module).__name__} ({error}); it runs eagerly", stacklevel=3)
            return None


class TracedEngine(Engine):
    """A frozen TorchScript trace; the trace fixes a (B,) timestep, which the call expands."""

    name = "traced"

    def __init__(self, frozen: torch.jit.ScriptModule, signature: DenoiserSignature) -> None:
        self.frozen, self.signature = frozen, signature

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        return self.frozen(sample, torch.as_tensor(timestep).reshape(-1).expand(sample.shape[0]), condition)


# -- what the exported engines (onnx, openvino) share ------------------------------------------


def _numpy(tensor: torch.Tensor):
    return tensor.detach().cpu().contiguous().numpy()


@contextlib.contextmanager
def _quiet():
    """Silence an exporter's progress prints, warnings and log lines (its errors still raise)."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [logger.level for logger in loggers]
    try:
        for logger in loggers:
            logger.setLevel(logging.ERROR)
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


def _first_line(error: BaseException) -> str:
    """The root cause's first line, without terminal colours (an exporter wraps the reason in its own errors)."""
    while error.__cause__ is not None:
        error = error.__cause__
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error)).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"[:300]


def max_difference(engine: Engine, module: nn.Module, signature: DenoiserSignature) -> float:
    """The largest absolute difference between ``engine`` and ``module`` on the check inputs."""
    parameter = next(module.parameters(), None)
    inputs = signature.check_inputs(device=parameter.device if parameter is not None else "cpu")
    with torch.inference_mode():
        expected = module(*inputs)
        got = engine(*inputs)
    if got.shape != expected.shape:
        return float("inf")
    return float((got.float().cpu() - expected.float().cpu()).abs().max())
