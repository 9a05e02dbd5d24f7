"""The OpenVINO engine: the module converted by OpenVINO's PyTorch frontend, checked against torch."""

from __future__ import annotations

import threading
from typing import Any

import torch
from torch import nn

from fasa.sampling.engines.base import (
    CHECK_TOLERANCE,
    DenoiserSignature,
    Engine,
    _first_line,
    _numpy,
    _quiet,
    max_difference,
)
from fasa.sampling.options import EngineError


class OpenVINOEngine(Engine):
    """The module converted by OpenVINO's PyTorch frontend, compiled for the CPU in f32.

    Converted from the module, not from the ONNX graph (OpenVINO's ONNX path fails on the
    U-Net's Mish on some CPUs). An infer request is not thread-safe and reuses its output
    buffer, so each thread gets its own and every output is copied.
    """

    name = "openvino"

    def __init__(self, module: nn.Module, signature: DenoiserSignature, threads: int) -> None:
        import openvino as ov

        with torch.inference_mode(False), _quiet():
            model = ov.convert_model(module.eval(), example_input=signature.example(batch=2))
        config = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"}
        self.compiled = ov.Core().compile_model(model, "CPU", config)
        self.signature = signature
        self._local = threading.local()

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        request = getattr(self._local, "request", None)
        if request is None:
            request = self._local.request = self.compiled.create_infer_request()
        t = self.signature.batch_timestep(timestep, sample.shape[0], "cpu")
        result = request.infer([_numpy(sample), t.numpy(), _numpy(condition)])
        return torch.from_numpy(result[0].copy())


def _openvino(module: nn.Module, signature: DenoiserSignature, threads: int, device: str) -> OpenVINOEngine:
    if device != "cpu":
        raise EngineError("the openvino engine runs on the CPU only here")
    try:
        import openvino  # noqa: F401
    except ImportError as error:
        raise EngineError(f"openvino is not installed ({error}); pip install 'fasa[engines]'") from None
    try:
        engine = OpenVINOEngine(module, signature, threads)
        difference = max_difference(engine, module, signature)
    except Exception as error:
        raise EngineError(f"converting {type(module).__name__} with OpenVINO failed ({_first_line(error)})") from None
    if not difference <= CHECK_TOLERANCE:
        raise EngineError(f"OpenVINO's {type(module).__name__} differs from torch by {difference:.2e}")
    return engine
