"""The denoiser engines: every shipped checkpoint's golden actions under ONNX Runtime and OpenVINO, the
export cache (keyed by the weights and the exporter, refreshed when stale), the checks on a graph before it
runs, the one-line fallback, auto's per-batch-size choice, and the engine option on the commands."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fasa.cli import main
from fasa.policies.diffusion_policy import DiffusionPolicy
from fasa.sampling import engines
from fasa.sampling.engines import (
    AutoEngine,
    DenoiserSignature,
    EngineError,
    build_engine,
    check_graph,
    max_difference,
    onnx_graph,
    weights_key,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_shipped import (  # noqa: E402
    CHECKPOINTS,
    GOLDEN,
    SAMPLERS,
    SHIPPED,
    golden_index,
    golden_observation,
    numerics_environment,
)

ACTION_TOLERANCE = 1e-5
"""The issue's contract: an engine's actions within 1e-5 of torch's, for every shipped checkpoint."""
ENGINES = ("onnxruntime", "openvino")


@pytest.fixture(scope="session", autouse=True)
def engine_cache(tmp_path_factory):
    """Exports go to a cache of this session's own, never the user's."""
    directory = tmp_path_factory.mktemp("fasa-cache")
    previous = engines.os.environ.get(engines.CACHE_ENV)
    engines.os.environ[engines.CACHE_ENV] = str(directory)
    yield directory
    if previous is None:
        engines.os.environ.pop(engines.CACHE_ENV, None)
    else:
        engines.os.environ[engines.CACHE_ENV] = previous


def signature_of(policy: DiffusionPolicy) -> DenoiserSignature:
    c = policy.config
    return DenoiserSignature((c.pred_horizon, c.act_dim), c.global_cond_dim, policy.objective.timestep_dtype)


def sampled(policy: DiffusionPolicy) -> dict[str, np.ndarray]:
    """The golden file's actions of ``policy`` (each sampler and step count of test_shipped, seed 0)."""
    encoding = policy.encode(golden_observation(policy))
    own = (policy.config.sampler, policy.config.num_inference_steps)
    samplers = [(n, k) for n, k in SAMPLERS if n in policy.objective.samplers]
    actions = {}
    for name, steps in samplers + ([own] if own not in samplers else []):
        policy.use_sampler(name, steps)
        actions[f"{name}{steps}"] = policy.generate(encoding, steps, torch.Generator().manual_seed(0))
    return actions


@pytest.mark.slow
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("task", SHIPPED)
def test_every_shipped_checkpoint_samples_its_golden_actions_under_the_engine(task, engine, capsys):
    assert torch.get_num_threads() == 1
    policy = DiffusionPolicy.load(CHECKPOINTS / task, engine=engine)
    assert policy.engine == engine, capsys.readouterr().err  # not a fallback
    got = sampled(policy)
    reference = sampled(DiffusionPolicy.load(CHECKPOINTS / task))  # the eager module, this machine's bits
    golden = np.load(GOLDEN)
    exact = golden_index(golden)[1][task] == numerics_environment()
    for key, actions in got.items():
        assert np.abs(actions - reference[key]).max() <= ACTION_TOLERANCE, (task, engine, key)
        if exact:  # the golden traced actions, where they were written on this torch and CPU
            assert np.abs(actions - golden[f"{task}/traced/{key}"]).max() <= ACTION_TOLERANCE, (task, engine, key)


@pytest.mark.slow
def test_the_export_is_cached_by_weights_and_exporter(engine_cache, monkeypatch):
    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1-dit")
    signature = signature_of(policy)
    path, fresh = onnx_graph(policy.denoiser, signature)
    assert path.parent == engine_cache / "onnx" and path.exists()
    stamp = path.stat().st_mtime_ns
    again, fresh_again = onnx_graph(policy.denoiser, signature)
    assert again == path and not fresh_again and path.stat().st_mtime_ns == stamp  # reused, not exported
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["versions"]["torch"] == torch.__version__
    # other weights: another key, so a stale graph is never run for them
    with torch.no_grad():
        next(policy.denoiser.parameters()).add_(1e-3)
    changed, changed_fresh = onnx_graph(policy.denoiser, signature)
    assert changed != path and changed_fresh
    # another exporter (or this module's export changing): another key too
    key = weights_key(policy.denoiser, signature)
    monkeypatch.setattr(engines.onnx, "EXPORT_VERSION", engines.EXPORT_VERSION + 1)  # where the key reads it
    assert weights_key(policy.denoiser, signature) != key


@pytest.mark.slow
def test_a_damaged_cached_graph_is_exported_again(engine_cache, capsys):
    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1-flow")
    signature = signature_of(policy)
    path, _ = onnx_graph(policy.denoiser, signature)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a truncated file, as a crash leaves one
    engine = build_engine("onnxruntime", policy.denoiser, signature)
    assert engine.name == "onnxruntime" and engine.fallback is None
    assert max_difference(engine, policy.denoiser, signature) <= engines.CHECK_TOLERANCE
    assert capsys.readouterr().err == ""


def _graph_with(tmp_path: Path, domain: str) -> Path:
    import onnx
    from onnx import TensorProto, helper

    node = helper.make_node("Relu", ["x"], ["y"], domain=domain)
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )
    opsets = [helper.make_opsetid("", 18)] + ([helper.make_opsetid(domain, 1)] if domain else [])
    path = tmp_path / f"graph-{domain or 'standard'}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=opsets), str(path))
    return path


def test_a_graph_with_custom_operators_is_refused_before_it_loads(tmp_path):
    check_graph(_graph_with(tmp_path, ""))  # standard operators: accepted
    with pytest.raises(EngineError, match="beyond the standard ones"):
        check_graph(_graph_with(tmp_path, "com.example.custom"))


def _external(tensor):
    from onnx import TensorProto

    tensor.data_location = TensorProto.EXTERNAL
    entry = tensor.external_data.add()
    entry.key, entry.value = "location", "../../elsewhere.bin"
    return tensor


@pytest.mark.parametrize("where", ["initializer", "constant", "subgraph"])
def test_a_graph_reading_tensors_from_other_files_is_refused_wherever_the_tensor_sits(tmp_path, where):
    """External data would make the runtime read files the graph names; refused whether the tensor is an
    initializer, a Constant node's value, or a constant inside a subgraph (an If branch)."""
    import onnx
    from onnx import TensorProto, helper

    def tensor(name, value, kind=TensorProto.FLOAT, dims=(1,)):
        return helper.make_tensor(name, kind, list(dims), [value])

    def info(name):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1])

    multiply = helper.make_node("Mul", ["x", "w"], ["y"])
    if where == "initializer":
        graph = helper.make_graph([multiply], "g", [info("x")], [info("y")], initializer=[_external(tensor("w", 2.0))])
    else:
        value = _external(tensor("w", 2.0)) if where == "constant" else tensor("w", 2.0)
        nodes = [helper.make_node("Constant", [], ["w"], value=value), multiply]
        if where == "subgraph":
            inner = helper.make_node("Constant", [], ["c"], value=_external(tensor("c", 1.0)))
            branch = helper.make_graph([inner], "b", [], [info("c")])
            condition = helper.make_node("Constant", [], ["k"], value=tensor("k", True, TensorProto.BOOL, ()))
            choose = helper.make_node("If", ["k"], ["w"], then_branch=branch, else_branch=branch)
            nodes = [condition, choose, multiply]
        graph = helper.make_graph(nodes, "g", [info("x")], [info("y")])
    path = tmp_path / f"{where}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))
    with pytest.raises(EngineError, match="keeps tensors in external files"):
        check_graph(path)


@pytest.mark.slow
def test_a_missing_cuda_provider_leaves_the_cached_graph_alone(engine_cache, monkeypatch):
    """Asking for ONNX Runtime on a GPU it cannot drive is a fallback, not a reason to export the graph again."""
    import onnxruntime

    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1-dit")
    signature = signature_of(policy)
    path, _ = onnx_graph(policy.denoiser, signature)
    before = path.stat().st_mtime_ns
    monkeypatch.setattr(onnxruntime, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.raises(EngineError, match="no CUDAExecutionProvider"):
        engines._onnxruntime(policy.denoiser, signature, 1, "cuda", None)
    assert path.exists() and path.stat().st_mtime_ns == before


@torch.library.custom_op("fasa_test::soft_clip", mutates_args=())
def soft_clip(x: torch.Tensor) -> torch.Tensor:
    return torch.tanh(x)


@soft_clip.register_fake
def _(x):
    return torch.empty_like(x)


class NotExportable(torch.nn.Module):
    """A denoiser calling an operator that ONNX has no translation for (as the DiT's rms_norm was for the
    legacy exporter): torch runs it, the export fails."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(1))

    def forward(self, sample, timestep, condition):
        return soft_clip(sample) * self.scale


@pytest.mark.slow
def test_an_export_that_fails_falls_back_to_torch_with_one_line(capsys):
    signature = DenoiserSignature((4, 2), 3, torch.long)
    engine = build_engine("onnxruntime", NotExportable(), signature)
    err = capsys.readouterr().err.strip()
    assert engine.name in ("traced", "eager") and engine.fallback
    assert len(err.splitlines()) == 1 and err.startswith("fasa: engine onnxruntime unavailable")
    sample = torch.randn(2, 4, 2)
    assert torch.allclose(engine(sample, torch.tensor(3), torch.zeros(2, 3)), torch.tanh(sample))


def test_a_missing_engine_package_falls_back_with_one_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # what Python does for a package not installed
    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1-dit", engine="onnxruntime")
    err = capsys.readouterr().err.strip()
    assert policy.engine == "traced" and "onnxruntime is not installed" in policy._engine.fallback
    assert len(err.splitlines()) == 1 and "pip install 'fasa[engines]'" in err


@pytest.mark.slow
def test_auto_picks_per_batch_bucket_and_samples_the_same_actions():
    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1", engine="auto")
    auto = policy._engine
    assert isinstance(auto, AutoEngine) and {"traced", "onnxruntime", "openvino"} <= set(auto.candidates)
    signature = signature_of(policy)
    for batch in (1, 3, 8):
        sample, timestep, condition = signature.check_inputs(batch)
        with torch.inference_mode():
            got, want = auto(sample, timestep, condition), policy.denoiser(sample, timestep, condition)
        assert (got - want).abs().max() <= engines.CHECK_TOLERANCE
    # 3 falls in the bucket of 4; each measured bucket keeps the candidate that was fastest there
    assert set(auto.choices) == {1, 4, 8}
    for bucket, choice in auto.choices.items():
        assert choice == min(auto.timings[bucket], key=auto.timings[bucket].get)
    eager = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1")
    observation = golden_observation(eager)
    for p in (policy, eager):
        p.use_sampler("ddim", 16)
    actions = [p.generate(p.encode(observation), 16, torch.Generator().manual_seed(0)) for p in (policy, eager)]
    assert np.abs(actions[0] - actions[1]).max() <= ACTION_TOLERANCE


@pytest.mark.slow
@pytest.mark.parametrize("engine", ENGINES)
def test_the_engine_takes_every_timestep_form_the_samplers_hand_out(engine):
    for task in ("PickCube-v1", "PickCube-v1-flow"):
        policy = DiffusionPolicy.load(CHECKPOINTS / task, engine=engine)
        signature, denoiser = signature_of(policy), policy._engine
        sample, timestep, condition = signature.check_inputs(3)
        with torch.inference_mode():
            want = policy.denoiser(sample, timestep[:1].expand(3), condition)
            for form in (timestep[0], timestep[:1], timestep[:1].expand(3), timestep[0].item()):
                assert (denoiser(sample, form, condition) - want).abs().max() <= engines.CHECK_TOLERANCE


def test_the_traced_default_is_unchanged():
    """Without an engine the policy samples as every committed run did: eager, or traced bit for bit."""
    policy = DiffusionPolicy.load(CHECKPOINTS / "PickCube-v1")
    assert policy.engine == "eager" and not policy.traced
    assert policy.trace_for_inference().engine == "traced" and policy.traced
    assert "_engine" not in "".join(policy.state_dict())  # the engine is no part of the weights


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--engine", "tensorrt"], "--engine must be one of"),
        (
            ["eval", "--engine", "onnxruntime", "--trace", "False", "--episodes", "1", "--max-episode-steps", "1"],
            "disagree",
        ),
        (["bench", "--engine", "fast"], "--engine must be one of"),
        (["calibrate", "--engine", "openvino", "--device", "tpu"], "--device must be one of"),
        (["timing", "--engines", "auto"], "--engines takes"),
    ],
)
def test_engine_option_mistakes_are_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: ") and message in err and len(err.splitlines()) == 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU: --device cuda is valid here")
@pytest.mark.parametrize("command", ["eval", "bench", "calibrate", "tune", "serve", "timing"])
def test_device_cuda_without_a_gpu_is_a_one_line_error(command, capsys):
    required = ["--policy", str(CHECKPOINTS / "PickCube-v1")] if command == "serve" else []
    with pytest.raises(SystemExit) as exit_info:
        main([command, *required, "--device", "cuda"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "fasa: error: --device cuda: torch sees no CUDA GPU on this machine (torch.cuda.is_available() is False)"
    )


@pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA GPU: the GPU test runs where torch.cuda.is_available()"
)
@pytest.mark.parametrize("task", ["PickCube-v1", "PickCube-v1-dit", "PickCube-v1-flow"])
def test_a_policy_on_the_gpu_samples_the_cpu_actions(task):
    cpu = DiffusionPolicy.load(CHECKPOINTS / task)
    for engine in ("eager", "traced"):
        gpu = DiffusionPolicy.load(CHECKPOINTS / task, engine=engine, device="cuda")
        assert gpu.device.type == "cuda"
        got, want = sampled(gpu), sampled(cpu)
        for key in want:
            assert np.abs(got[key] - want[key]).max() <= 1e-4, (task, engine, key)


def test_a_run_folder_records_its_engine_and_refuses_another_on_resume(tmp_path):
    from fasa.errors import UsageError
    from fasa.eval.results import open_run

    request = {"task": "PickCube-v1", "policy": "p", "sampler": "ddim", "base_steps": 16, "episodes": 1, "seed": 0}
    folder = open_run(tmp_path / "run", request, "onnxruntime")
    assert json.loads((tmp_path / "run" / "run.json").read_text())["engine"] == "onnxruntime"
    folder.release()
    open_run(tmp_path / "run", request, None).release()  # leaving the option out resumes with the recorded one
    with pytest.raises(UsageError, match="measured with the engine onnxruntime; resuming it traced would mix"):
        open_run(tmp_path / "run", request, True)


def test_a_cache_another_user_could_write_is_refused(tmp_path):
    from fasa.sampling.engines import EngineError, check_private

    graph = tmp_path / "graph.onnx"
    graph.write_bytes(b"planted")
    graph.chmod(0o600)
    check_private(graph)  # private: accepted
    for mode in (0o666, 0o620):
        graph.chmod(mode)
        with pytest.raises(EngineError, match="owned by another user or writable by others"):
            check_private(graph)


@pytest.mark.sim
def test_an_auto_run_records_the_engine_it_measured_fastest_by_name(maniskill, tmp_path):
    from fasa.eval.default_engine import measured_fastest

    out = tmp_path / "run"
    main(
        ["eval", "--task", "PickCube-v1", "--policy", str(CHECKPOINTS / "PickCube-v1-dit"), "--modes", "baseline",
         "--episodes", "1", "--max-episode-steps", "3", "--engine", "auto", "--out", str(out)]
    )  # fmt: skip
    line = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    fastest = measured_fastest(CHECKPOINTS / "PickCube-v1-dit", "dpm", 5)  # one robot: batch 1, read from the cache
    assert fastest in ("traced", "onnxruntime", "openvino")
    assert line["engine"] == json.loads((out / "run.json").read_text())["engine"] == fastest


@pytest.mark.slow
def test_fasa_timing_measures_each_engine_against_traced_at_a_tiny_budget():
    from fasa.bench.timing import engine_timing, format_engines

    result = engine_timing(("onnxruntime",), thread_counts=(1,), batches=(1,), rounds=1)
    assert result["device"] == "cpu" and result["skipped"] == {}
    assert {(row["network"], row["batch"], row["threads"]) for row in result["per_call"]} == {
        ("unet", 1, 1), ("dit", 1, 1), ("flow", 1, 1)
    }  # fmt: skip
    for row in result["per_call"] + result["per_request"]:
        assert set(row["engines"]) == {"traced", "onnxruntime"} and row["engines"]["traced"]["ratio"] == 1.0
    for row in result["per_request"]:
        assert row["engines"]["onnxruntime"]["max_abs_action_difference"] <= ACTION_TOLERANCE
    assert "| unet ddim 16 |" in format_engines(result)


def test_a_gpu_run_records_its_device_and_a_cpu_run_cannot_resume_it(tmp_path, monkeypatch):
    from fasa.errors import UsageError
    from fasa.eval.evaluate import EvalArgs
    from fasa.eval.results import open_run

    cpu = EvalArgs(task="PickCube-v1", modes=("baseline",), episodes=1, out=tmp_path / "run")
    assert "device" not in cpu.request()  # a CPU run's run.json is as it always was
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # only to build the arguments: nothing runs
    gpu = EvalArgs(task="PickCube-v1", modes=("baseline",), episodes=1, out=tmp_path / "run", device="cuda")
    assert gpu.request()["device"] == "cuda"
    open_run(tmp_path / "run", gpu.request(), None).release()
    assert json.loads((tmp_path / "run" / "run.json").read_text())["device"] == "cuda"
    with pytest.raises(UsageError, match="device 'cuda' there, None now"):
        open_run(tmp_path / "run", cpu.request(), None)
