"""The denoiser call: one object, whichever runtime computes it.

A request's time is almost all denoiser calls, so the runtime that computes them is chosen
here by one name, the ``--engine`` of every command that samples:

* ``eager``: the torch module as it is;
* ``traced``: a TorchScript trace of it, frozen (the weights folded into the graph), which skips
  Python dispatch; the default;
* ``onnxruntime``: the module exported to ONNX (torch's dynamo exporter, a dynamic batch
  dimension) and run by ONNX Runtime's CPU provider, or its CUDA provider for ``cuda``;
* ``openvino``: the module converted by OpenVINO's PyTorch frontend, compiled for the CPU in f32;
* ``auto``: per batch size, whichever of these is fastest on this machine, measured on the first
  calls at that size (see :class:`AutoEngine`).

Every engine is a :data:`~fasa.sampling.Denoiser`: ``engine(sample (B, H, A), timestep (B,) or
0-d, condition (B, C)) -> torch.Tensor``. An engine that cannot be had (its package missing, its
export or its check failing) gives way to ``traced`` with one line on stderr saying why;
``engine.fallback`` keeps that line.

The ONNX graph is derived, never a source: it is exported on first use into the user's cache
(:func:`cache_dir`), under a key hashing the weights, the network's shapes and the exporter's
versions, so changed weights or a new exporter export again; the checkpoint's safetensors stay
the one copy of the weights. Before a graph runs it is checked: only standard ONNX operators
(no custom domain, no functions, no external data), and its output on a fixed input within
:data:`CHECK_TOLERANCE` of the torch module's; a cached file that fails is exported anew.

One file per job: :mod:`~fasa.sampling.engines.base` (the signature, the Engine base, eager and
traced), :mod:`~fasa.sampling.engines.onnx` (the export, its cache and checks, ONNX Runtime),
:mod:`~fasa.sampling.engines.openvino`, :mod:`~fasa.sampling.engines.auto`, and
:mod:`~fasa.sampling.engines.build` (``build_engine``, the one name-to-engine rule). Every name
the single module had is importable from here.
"""

from __future__ import annotations

# a name aliased to itself is outside __all__ but was the single module's, and code still reaches it here
# (the tests point engines.os.environ at their own cache and call engines._onnxruntime)
import os as os

from fasa.sampling.engines.auto import AUTO_BUCKETS, AutoEngine
from fasa.sampling.engines.base import (
    CHECK_TOLERANCE,
    DenoiserSignature,
    EagerEngine,
    Engine,
    TracedEngine,
    freeze_module,
    max_difference,
)
from fasa.sampling.engines.build import build_engine
from fasa.sampling.engines.onnx import (
    CACHE_ENV,
    OnnxRuntimeEngine,
    cache_dir,
    check_graph,
    export_onnx,
    exporter_versions,
    onnx_graph,
    weights_key,
)
from fasa.sampling.engines.onnx import EXPORT_VERSION as EXPORT_VERSION
from fasa.sampling.engines.onnx import STANDARD_DOMAINS as STANDARD_DOMAINS
from fasa.sampling.engines.onnx import _onnxruntime as _onnxruntime
from fasa.sampling.engines.onnx import check_private as check_private
from fasa.sampling.engines.openvino import OpenVINOEngine
from fasa.sampling.engines.openvino import _openvino as _openvino
from fasa.sampling.options import (
    DEFAULT_ENGINE,
    DEVICES,
    ENGINES,
    EngineError,
    check_device,
    check_engine,
    check_options,
)

__all__ = [
    "AUTO_BUCKETS",
    "CACHE_ENV",
    "CHECK_TOLERANCE",
    "DEFAULT_ENGINE",
    "DEVICES",
    "ENGINES",
    "AutoEngine",
    "DenoiserSignature",
    "EagerEngine",
    "Engine",
    "EngineError",
    "OnnxRuntimeEngine",
    "OpenVINOEngine",
    "TracedEngine",
    "build_engine",
    "cache_dir",
    "check_device",
    "check_engine",
    "check_options",
    "check_graph",
    "export_onnx",
    "exporter_versions",
    "freeze_module",
    "max_difference",
    "onnx_graph",
    "weights_key",
]
