"""The ONNX Runtime engine and its graph: exported on first use into a private cache keyed by the weights and
the exporter, and checked (standard operators only, no external data, the torch module's outputs) before it runs."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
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

EXPORT_VERSION = 1
"""This module's own part of the cache key: bump it when the export itself changes."""
STANDARD_DOMAINS = ("", "ai.onnx")
"""The ONNX operator domains a graph may use: the standard operators only, no custom ones."""
CACHE_ENV = "FASA_CACHE_DIR"
"""Overrides where exported graphs are cached."""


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
