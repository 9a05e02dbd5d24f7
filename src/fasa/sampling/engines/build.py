"""The engine by name: ``build_engine`` builds the one asked for, or ``traced`` in its place."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from fasa.sampling.engines.auto import AutoEngine
from fasa.sampling.engines.base import DenoiserSignature, EagerEngine, Engine, TracedEngine, _say, freeze_module
from fasa.sampling.engines.onnx import _onnxruntime, cache_dir, weights_key
from fasa.sampling.engines.openvino import _openvino
from fasa.sampling.options import EngineError, check_engine


def _torch(name: str, module: nn.Module, signature: DenoiserSignature, device: str) -> Engine:
    if name == "traced":
        frozen = freeze_module(module, signature.example(device=device))
        if frozen is not None:
            return TracedEngine(frozen, signature)
        engine = EagerEngine(module)
        engine.fallback = "TorchScript could not trace the denoiser"
        return engine
    return EagerEngine(module)


def build_engine(
    name: str,
    module: nn.Module,
    signature: DenoiserSignature,
    *,
    device: str = "cpu",
    threads: int | None = None,
    directory: Path | None = None,
) -> Engine:
    """The engine ``name`` for ``module`` (a denoiser of ``signature``), or ``traced`` in its place.

    ``threads``: the intra-op threads of ONNX Runtime / OpenVINO (default torch's current count);
    ``directory``: the cache (default :func:`cache_dir`). The module must already be on ``device``.
    An engine that cannot be built says why in one line on stderr and gives way to ``traced``.
    """
    check_engine(name)
    module.eval()
    threads = threads or torch.get_num_threads()
    if name in ("eager", "traced"):
        return _torch(name, module, signature, device)
    if name == "auto":
        candidates: dict[str, Engine] = {"traced": _torch("traced", module, signature, device)}
        for other in ("onnxruntime", "openvino"):
            if other == "openvino" and device != "cpu":
                continue
            try:
                candidates[other] = (
                    _onnxruntime(module, signature, threads, device, directory)
                    if other == "onnxruntime"
                    else _openvino(module, signature, threads, device)
                )
            except EngineError as error:
                _say(f"engine auto: leaving out {other} ({error})")
        return AutoEngine(candidates, store=auto_store(module, signature, device, threads, directory))
    try:
        if name == "onnxruntime":
            return _onnxruntime(module, signature, threads, device, directory)
        return _openvino(module, signature, threads, device)
    except EngineError as error:
        engine = _torch("traced", module, signature, device)
        engine.fallback = f"engine {name} unavailable: {error}"
        _say(f"engine {name} unavailable, running {engine.name} instead: {error}")
        return engine


def auto_store(
    module: nn.Module, signature: DenoiserSignature, device: str, threads: int, directory: Path | None
) -> Path:
    """Where ``auto`` keeps what it measured for ``module`` on this machine: beside the exported graphs, keyed by
    the weights and the exporter (as the graph is), the device and the thread count."""
    key = weights_key(module, signature)
    return (directory or cache_dir()) / "auto" / f"{type(module).__name__}-{key}-{device}-t{threads}.json"


def fastest_engine(engine: Engine, signature: DenoiserSignature, batch: int = 1, device: str = "cpu") -> str:
    """The engine that computes a call of ``batch`` under ``engine``: for ``auto`` the one it measured fastest
    (measuring now, on the zeros a trace is made on, where this machine has not measured it), else its own name."""
    if isinstance(engine, AutoEngine):
        return engine.choose(*signature.example(batch, device)).name
    return engine.name
