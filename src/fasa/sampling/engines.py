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
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import re
import statistics
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from fasa.sampling.options import (
    DEFAULT_ENGINE,
    DEVICES,
    ENGINES,
    EngineError,
    check_device,
    check_engine,
    check_options,
)

EXPORT_VERSION = 1
"""This module's own part of the cache key: bump it when the export itself changes."""
CHECK_TOLERANCE = 1e-4
"""An exported graph's largest allowed difference from the torch module on the check input."""
STANDARD_DOMAINS = ("", "ai.onnx")
"""The ONNX operator domains a graph may use: the standard operators only, no custom ones."""
CACHE_ENV = "FASA_CACHE_DIR"
"""Overrides where exported graphs are cached."""
AUTO_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
"""Batch sizes ``auto`` measures at; a call is decided by the smallest bucket at least its size."""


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


class OnnxRuntimeEngine(Engine):
    """An ONNX graph in an ONNX Runtime session (thread-safe: one session serves every thread)."""

    name = "onnxruntime"

    def __init__(self, path: Path, signature: DenoiserSignature, threads: int, device: str = "cpu") -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        if device == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise EngineError("onnxruntime has no CUDAExecutionProvider here (pip install onnxruntime-gpu)")
            providers = ["CUDAExecutionProvider"]
        else:
            providers = ["CPUExecutionProvider"]
        # no custom-op library is ever registered: the session runs the standard operators only
        self.session = ort.InferenceSession(str(path), options, providers=providers)
        self.path, self.signature, self.device = path, signature, device
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.numpy_timestep = torch.empty(0, dtype=signature.timestep_dtype).numpy().dtype

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        batch = sample.shape[0]
        t = self.signature.batch_timestep(timestep, batch, "cpu")
        feeds = dict(
            zip(
                self.inputs,
                (_numpy(sample), t.numpy().astype(self.numpy_timestep, copy=False), _numpy(condition)),
                strict=True,
            )
        )
        output = torch.from_numpy(self.session.run(None, feeds)[0])
        return output if sample.device.type == "cpu" else output.to(sample.device)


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


def _numpy(tensor: torch.Tensor):
    return tensor.detach().cpu().contiguous().numpy()


class AutoEngine(Engine):
    """Per batch size, the fastest of ``candidates`` on this machine.

    The first call at a batch size of a new bucket (:data:`AUTO_BUCKETS`) times every candidate on
    that call's own inputs, in interleaved rounds (medians: the machine is shared), and the bucket
    keeps the winner for the life of the engine; the call returns the winner's output. A server's
    warm-up, which calls every batch size, so measures before the first request.
    """

    name = "auto"

    def __init__(self, candidates: dict[str, Engine], rounds: int = 5) -> None:
        if not candidates:
            raise ValueError("auto needs at least one candidate engine")
        self.candidates, self.rounds = candidates, rounds
        self.choices: dict[int, str] = {}
        """The engine each measured bucket runs on."""
        self.timings: dict[int, dict[str, float]] = {}
        """Each bucket's median milliseconds per candidate."""
        self._lock = threading.Lock()

    @staticmethod
    def bucket(batch: int) -> int:
        return next((b for b in AUTO_BUCKETS if b >= batch), AUTO_BUCKETS[-1])

    def choose(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> Engine:
        bucket = self.bucket(sample.shape[0])
        if bucket not in self.choices:
            with self._lock:
                if bucket not in self.choices:
                    self.timings[bucket] = self._measure(sample, timestep, condition)
                    self.choices[bucket] = min(self.timings[bucket], key=self.timings[bucket].get)
        return self.candidates[self.choices[bucket]]

    def _measure(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> dict[str, float]:
        if len(self.candidates) == 1:
            return {next(iter(self.candidates)): 0.0}
        times: dict[str, list[float]] = {name: [] for name in self.candidates}
        for engine in self.candidates.values():  # warm-up: a first call at a new shape builds kernels
            engine(sample, timestep, condition)
        # a GPU returns before it has computed: wait for it, or the clock reads the launch only
        synchronize = torch.cuda.synchronize if sample.device.type == "cuda" else (lambda: None)
        for _ in range(self.rounds):
            for name, engine in self.candidates.items():
                synchronize()
                start = time.perf_counter()
                engine(sample, timestep, condition)
                synchronize()
                times[name].append((time.perf_counter() - start) * 1e3)
        return {name: statistics.median(values) for name, values in times.items()}

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        return self.choose(sample, timestep, condition)(sample, timestep, condition)

    def describe(self) -> dict:
        return {**super().describe(), "candidates": list(self.candidates), "choices": dict(self.choices)}


# -- the exported graph and its cache ----------------------------------------------------------


def cache_dir() -> Path:
    """Where derived files go: $FASA_CACHE_DIR, else $XDG_CACHE_HOME/fasa, else ~/.cache/fasa."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "fasa"


def exporter_versions() -> dict[str, str]:
    """The versions that decide an exported graph besides the weights (part of its cache key)."""
    versions = {"fasa_export": str(EXPORT_VERSION), "torch": torch.__version__}
    for package in ("onnx", "onnxscript"):
        try:
            versions[package] = __import__(package).__version__
        except ImportError:
            versions[package] = "missing"
    return versions


def weights_key(module: nn.Module, signature: DenoiserSignature) -> str:
    """A hash of ``module``'s class, weights and buffers, the signature and the exporter's versions."""
    digest = hashlib.sha256()
    header = {
        "class": f"{type(module).__module__}.{type(module).__qualname__}",
        "signature": [list(signature.sample_shape), signature.cond_dim, str(signature.timestep_dtype)],
        "versions": exporter_versions(),
    }
    digest.update(json.dumps(header, sort_keys=True).encode())
    for name, tensor in sorted(module.state_dict().items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()[:24]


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


def export_onnx(module: nn.Module, signature: DenoiserSignature, path: Path) -> Path:
    """Export ``module`` to ``path`` with torch's dynamo exporter, the batch dimension dynamic.

    Written beside ``path`` first and renamed into place, so a reader never sees half a file.
    """
    # the dynamo exporter: the legacy one fails on the DiT's rms_norm
    batch = torch.export.Dim("batch", min=1, max=4096)
    parameter = next(module.parameters(), None)
    device = parameter.device if parameter is not None else torch.device("cpu")
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    # a fresh private file (O_EXCL, 0600): a guessable name could be a link another user planted
    handle, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    os.close(handle)
    partial = Path(name)
    try:
        with torch.inference_mode(False), _quiet():
            program = torch.onnx.export(
                module.eval(),
                signature.example(batch=2, device=device),  # a module on a GPU exports from inputs there
                dynamo=True,
                input_names=["sample", "timestep", "condition"],
                output_names=["output"],
                dynamic_shapes=({0: batch}, {0: batch}, {0: batch}),
                optimize=True,
                external_data=False,
            )
            program.save(str(partial), external_data=False)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path


def check_graph(path: Path) -> None:
    """Refuse a graph that could run anything but standard ONNX operators on its own bytes.

    Parses the protobuf only (nothing in it is executed): every node's domain must be a standard
    one, the model may declare no functions and keep no tensor in external files.
    """
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    if model.functions:
        raise EngineError(f"{path}: declares functions ({', '.join(f.name for f in model.functions)})")
    domains = {imp.domain for imp in model.opset_import} - set(STANDARD_DOMAINS)
    if domains:
        raise EngineError(f"{path}: imports operator domains {sorted(domains)} beyond the standard ones")

    def graphs(graph):
        yield graph
        for node in graph.node:
            for attribute in node.attribute:
                for sub in ([attribute.g] if attribute.HasField("g") else []) + list(attribute.graphs):
                    yield from graphs(sub)

    def tensors(graph):
        # every place a tensor's bytes may live: initializers (dense and sparse) and constant attributes
        yield from graph.initializer
        for sparse in graph.sparse_initializer:
            yield from (sparse.values, sparse.indices)
        for node in graph.node:
            for attribute in node.attribute:
                yield from ([attribute.t] if attribute.HasField("t") else []) + list(attribute.tensors)
                for sparse in ([attribute.sparse_tensor] if attribute.HasField("sparse_tensor") else []) + list(
                    attribute.sparse_tensors
                ):
                    yield from (sparse.values, sparse.indices)

    every = list(graphs(model.graph))
    custom = sorted({node.domain for graph in every for node in graph.node} - set(STANDARD_DOMAINS))
    if custom:
        raise EngineError(f"{path}: uses operators of domains {custom}")
    external = [
        t.name or "(unnamed)"
        for graph in every
        for t in tensors(graph)
        if t.data_location == onnx.TensorProto.EXTERNAL or len(t.external_data)
    ]
    if external:
        raise EngineError(f"{path}: keeps tensors in external files ({external[0]}, ...)")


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


def check_private(path: Path) -> None:
    """Refuse a cache folder or file that another user owns or may write: a graph planted there could pass the
    check on the check inputs and compute other actions elsewhere."""
    info = path.stat()
    if info.st_uid != os.getuid() or info.st_mode & 0o022:
        raise EngineError(
            f"{path} is owned by another user or writable by others; fasa runs only graphs from a private cache "
            f"(set ${CACHE_ENV} to a folder of your own)"
        )


def onnx_graph(module: nn.Module, signature: DenoiserSignature, directory: Path | None = None) -> tuple[Path, bool]:
    """The cached ONNX graph of ``module`` (exported now when missing); returns (path, exported now)."""
    directory = (directory or cache_dir()) / "onnx"
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    check_private(directory)
    path = directory / f"{type(module).__name__}-{weights_key(module, signature)}.onnx"
    if path.exists():
        check_private(path)
        return path, False
    export_onnx(module, signature, path)
    meta = {"versions": exporter_versions(), "signature": str(signature), "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return path, True


def _onnxruntime(
    module: nn.Module, signature: DenoiserSignature, threads: int, device: str, directory: Path | None
) -> OnnxRuntimeEngine:
    try:
        import onnxruntime
    except ImportError as error:
        raise EngineError(f"onnxruntime is not installed ({error}); pip install 'fasa[engines]'") from None
    if device == "cuda" and "CUDAExecutionProvider" not in onnxruntime.get_available_providers():
        # said before the cache is touched: a missing provider is no reason to export a good graph again
        raise EngineError("onnxruntime has no CUDAExecutionProvider here (pip install onnxruntime-gpu)")
    for attempt in range(2):
        try:
            path, fresh = onnx_graph(module, signature, directory)
        except ImportError as error:
            raise EngineError(f"the ONNX exporter is missing ({error}); pip install 'fasa[engines]'") from None
        except EngineError:
            raise
        except Exception as error:
            raise EngineError(f"exporting {type(module).__name__} to ONNX failed ({_first_line(error)})") from None
        try:
            check_graph(path)
            engine = OnnxRuntimeEngine(path, signature, threads, device)
            difference = max_difference(engine, module, signature)
            if not difference <= CHECK_TOLERANCE:
                raise EngineError(f"{path}: differs from the torch module by {difference:.2e} (> {CHECK_TOLERANCE})")
            return engine
        except Exception as error:
            if fresh or attempt:
                raise EngineError(_first_line(error)) from None
            # a cached file that no longer loads or agrees (truncated, an old bug): export it again
            path.unlink(missing_ok=True)
    raise AssertionError("unreachable")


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


def _first_line(error: BaseException) -> str:
    """The root cause's first line, without terminal colours (an exporter wraps the reason in its own errors)."""
    while error.__cause__ is not None:
        error = error.__cause__
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error)).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"[:300]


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
        return AutoEngine(candidates)
    try:
        if name == "onnxruntime":
            return _onnxruntime(module, signature, threads, device, directory)
        return _openvino(module, signature, threads, device)
    except EngineError as error:
        engine = _torch("traced", module, signature, device)
        engine.fallback = f"engine {name} unavailable: {error}"
        _say(f"engine {name} unavailable, running {engine.name} instead: {error}")
        return engine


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
