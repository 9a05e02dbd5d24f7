"""Micro-benchmarks: the controller's decision time and the samplers' per-step overhead.

Speed on a shared machine is noisy: each figure is the median of many repetitions, and
the sampler overhead is measured as a difference of interleaved runs in one process.
"""

from __future__ import annotations

import functools
import os
import statistics
import time
from pathlib import Path

import numpy as np

from fasa.bench.trace import synthetic_trace
from fasa.config import FASAConfig
from fasa.controller import FASAController
from fasa.feedback import Feedback


def controller_decision_us(repeats: int = 2000, feature_dim: int = 24) -> dict:
    """Median wall time of one ``FASAController.step`` (including building the Feedback)."""
    trace, _ = synthetic_trace(0, feature_dim=feature_dim)
    controller = FASAController(FASAConfig(base_steps=100))
    samples = []
    for i in range(repeats):
        item = trace[i % len(trace)]
        if i % len(trace) == 0:
            controller.reset()
        start = time.perf_counter()
        controller.step(Feedback(qpos=item.qpos, qvel=item.qvel, vision=item.vision, force=item.force))
        samples.append((time.perf_counter() - start) * 1e6)
    return {"median_us": statistics.median(samples), "p95_us": float(np.percentile(samples, 95)), "repeats": repeats}


def sampler_overhead(num_steps: int = 20, repeats: int = 15, threads: int | None = None) -> dict:
    """Per-step cost of the sampler loop beside one step of the reference ConditionalUnet1D.

    Runs, interleaved: the full sampler with the real U-Net, the same sampler with a
    zero-cost denoiser (its own overhead: scheduler math, noise, bookkeeping), and the bare
    U-Net forward, eager and traced. Reports medians per denoising step, in milliseconds.
    """
    import torch

    from fasa.policies.diffusion_policy.unet import ConditionalUnet1D, freeze_unet
    from fasa.sampling import DiffusersSampler, FlowMatchingSampler, make_scheduler

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    unet = ConditionalUnet1D(input_dim=4, global_cond_dim=84).eval()
    cond = torch.randn(1, 84)
    shape = (1, 16, 4)
    common = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    samplers = {
        "ddpm": DiffusersSampler(make_scheduler("ddpm", **common)),
        "ddim": DiffusersSampler(make_scheduler("ddim", **common)),
        "dpm": DiffusersSampler(make_scheduler("dpm", num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")),
        "flow": FlowMatchingSampler(),
    }

    def free(x, t, c):
        return torch.zeros_like(x)

    def model(x, t, c):
        return unet(x, t, c)

    rows: dict[str, dict[str, list[float]]] = {name: {"loop_only": [], "with_unet": []} for name in samplers}
    forward, traced_forward = [], []
    traced = freeze_unet(unet, shape[1], shape[2], cond.shape[1])
    with torch.inference_mode():
        for _ in range(3):  # warm-up (TorchScript also optimizes its graph on the first runs)
            unet(torch.randn(shape), torch.tensor(5), cond)
            if traced is not None:
                traced(torch.randn(shape), torch.tensor([5]), cond)
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(num_steps):
                unet(torch.randn(shape), torch.tensor(5), cond)
            forward.append((time.perf_counter() - start) / num_steps * 1e3)
            if traced is not None:
                start = time.perf_counter()
                for _ in range(num_steps):
                    traced(torch.randn(shape), torch.tensor([5]), cond)
                traced_forward.append((time.perf_counter() - start) / num_steps * 1e3)
            for name, sampler in samplers.items():
                for key, fn in (("loop_only", free), ("with_unet", model)):
                    start = time.perf_counter()
                    sampler.sample(fn, shape, num_steps, condition=cond, generator=torch.Generator().manual_seed(0))
                    rows[name][key].append((time.perf_counter() - start) / num_steps * 1e3)
    result = {
        "num_steps": num_steps,
        "repeats": repeats,
        "torch_threads": torch.get_num_threads(),
        "unet_params_m": round(sum(p.numel() for p in unet.parameters()) / 1e6, 2),
        "unet_forward_ms": statistics.median(forward),
        # DiffusionPolicy.trace_for_inference(), which `fasa eval` uses by default
        "unet_forward_traced_ms": statistics.median(traced_forward) if traced_forward else None,
        "samplers": {},
    }
    for name, row in rows.items():
        loop = statistics.median(row["loop_only"])
        result["samplers"][name] = {
            "overhead_ms_per_step": loop,
            "total_ms_per_step_with_unet": statistics.median(row["with_unet"]),
            "overhead_share": loop / statistics.median(row["with_unet"]),
        }
    return result


# -- the denoiser engines ------------------------------------------------------------------

ENGINE_NETWORKS = {"unet": "PickCube-v1", "dit": "PickCube-v1-dit", "flow": "PickCube-v1-flow"}
"""The shipped checkpoint timed for each network: Chi et al.'s U-Net, the RDT-style DiT, the flow DiT."""
ENGINE_REQUESTS = (("unet", "ddim", 16), ("unet", "dpm", 5), ("dit", "dpm", 5), ("flow", "euler", 10))
"""The whole requests timed: (network, sampler, steps)."""
REFERENCE_ENGINE = "traced"
"""The ratios' denominator: what every command used before the engines existed."""
README_BEGIN = "<!-- engine-timing:begin (fasa timing --readme docs/speed.md) -->"
README_END = "<!-- engine-timing:end -->"


def _interleaved(functions: dict[str, object], rounds: int, calls: int) -> dict[str, float]:
    """Median milliseconds per call of each function over ``rounds`` rounds, the order rotating each round
    (so no function always runs right after another's warm caches or a neighbour's burst)."""
    import torch

    # on a GPU a call returns before it has computed: wait for it, or the clock reads the launch only
    synchronize = torch.cuda.synchronize if torch.cuda.is_initialized() else (lambda: None)
    names = list(functions)
    times: dict[str, list[float]] = {name: [] for name in names}
    for round_index in range(rounds):
        order = names[round_index % len(names) :] + names[: round_index % len(names)]
        for name in order:
            function = functions[name]
            synchronize()
            start = time.perf_counter()
            for _ in range(calls):
                function()
            synchronize()
            times[name].append((time.perf_counter() - start) / calls * 1e3)
    return {name: statistics.median(values) for name, values in times.items()}


def _ratios(medians: dict[str, float]) -> dict[str, dict]:
    reference = medians[REFERENCE_ENGINE]
    return {name: {"ms": round(ms, 4), "ratio": round(ms / reference, 3)} for name, ms in medians.items()}


def _engines_for(policy, engines: tuple[str, ...], threads: int, device: str = "cpu") -> dict:
    """``policy``'s denoiser under each engine at ``threads`` threads; an engine that falls back is left out."""
    from fasa.sampling.engines import build_engine

    signature = policy.denoiser_signature
    built, skipped = {}, {}
    for name in dict.fromkeys((REFERENCE_ENGINE, *engines)):
        engine = build_engine(name, policy.denoiser, signature, device=device, threads=threads)
        if engine.fallback:
            skipped[name] = engine.fallback
        else:
            built[name] = engine
    return built, skipped


def engine_timing(
    engines: tuple[str, ...] = ("eager", "traced", "onnxruntime", "openvino"),
    thread_counts: tuple[int, ...] = (1, 2),
    batches: tuple[int, ...] = (1, 8),
    rounds: int = 15,
    device: str = "cpu",
) -> dict:
    """Every engine's denoiser call and whole request on the shipped PickCube policies, interleaved, on ``device``.

    Per call: each network at each batch size and thread count, the engines' calls on the same
    inputs interleaved round by round. Per request: :class:`fasa.runtime.FASARuntime.act` at a fixed
    step count (mode baseline) from one observation and seed, at the first thread count; each
    engine's actions are compared with the eager module's. Ratios are to the traced denoiser
    measured in the same rounds; below 1 is faster.
    """
    import numpy as np
    import torch

    from fasa.io import weights_digest
    from fasa.paths import find_policy
    from fasa.policies.diffusion_policy import DiffusionPolicy
    from fasa.runtime import FASARuntime

    previous_threads = torch.get_num_threads()
    policies, weights = {}, {}
    for net, task in ENGINE_NETWORKS.items():
        folder = find_policy(task)
        if folder is None:
            raise FileNotFoundError(f"the shipped checkpoint {task} is missing (fasa timing times it)")
        policies[net] = DiffusionPolicy.load(folder).to(device)
        weights[net] = weights_digest(folder)
    result: dict = {
        "device": device,
        "networks": ENGINE_NETWORKS,
        "weights": weights,  # which checkpoint each network's figures timed (fasa.io.weights_digest)
        "reference": REFERENCE_ENGINE,
        "rounds": rounds,
        "versions": _engine_versions(),
        "per_call": [],
        "per_request": [],
        "skipped": {},
    }
    try:
        for threads in thread_counts:
            torch.set_num_threads(threads)
            for net, policy in policies.items():
                built, skipped = _engines_for(policy, engines, threads, device)
                result["skipped"] |= {f"{net}/{name}": why for name, why in skipped.items()}
                c = policy.config
                for batch in batches:
                    generator = torch.Generator().manual_seed(batch)
                    inputs = tuple(
                        tensor.to(device)
                        for tensor in (
                            torch.randn(batch, c.pred_horizon, c.act_dim, generator=generator),
                            torch.full((batch,), 50, dtype=policy.objective.timestep_dtype),
                            torch.randn(batch, c.global_cond_dim, generator=generator),
                        )
                    )
                    with torch.inference_mode():
                        calls = {name: functools.partial(engine, *inputs) for name, engine in built.items()}
                        for call in calls.values():  # warm-up: first calls at a shape build kernels
                            call(), call()
                        per_call = max(2, int(40 / batch))
                        medians = _interleaved(calls, rounds, per_call)
                    result["per_call"].append(
                        {"network": net, "batch": batch, "threads": threads, "engines": _ratios(medians)}
                    )
        torch.set_num_threads(thread_counts[0])
        for net, sampler, steps in ENGINE_REQUESTS:
            policy = policies[net]
            policy.use_sampler(sampler, steps)
            built, _ = _engines_for(policy, engines, thread_counts[0], device)
            observation = _request_observation(policy)
            config = FASAConfig(base_steps=steps, mode="baseline", min_steps=1, max_steps=steps)
            runtime = FASARuntime(policy, config)
            policy._engine = None  # the eager module: the actions' reference
            reference = runtime.act(observation, generator=torch.Generator().manual_seed(0)).actions
            actions, requests = {}, {}
            for name, engine in built.items():
                policy._engine = engine
                actions[name] = runtime.act(observation, generator=torch.Generator().manual_seed(0)).actions
                requests[name] = functools.partial(_act, policy, runtime, observation, engine)
            for call in requests.values():  # warm-up
                call()
            medians = _interleaved(requests, rounds, 1)
            policy._engine = None
            rows = _ratios(medians)
            for name in rows:
                rows[name]["max_abs_action_difference"] = float(np.abs(actions[name] - reference).max())
            result["per_request"].append({"network": net, "sampler": sampler, "steps": steps, "engines": rows})
    finally:
        torch.set_num_threads(previous_threads)
    return result


def _act(policy, runtime, observation, engine) -> None:
    import torch

    policy._engine = engine
    result = runtime.act(observation, generator=torch.Generator().manual_seed(0))
    if result.steps != runtime.config.max_steps:
        raise AssertionError(f"a baseline request took {result.steps} steps, not {runtime.config.max_steps}")


def _request_observation(policy):
    import numpy as np

    c = policy.config
    return np.random.default_rng(1234).normal(size=(c.obs_horizon, c.obs_dim)).astype(np.float32)


def _engine_versions() -> dict[str, str]:
    import torch

    versions = {"torch": torch.__version__}
    for package in ("onnxruntime", "onnx", "onnxscript", "openvino"):
        try:
            versions[package] = __import__(package).__version__
        except ImportError:
            versions[package] = "missing"
    return versions


def format_engines(engines: dict) -> str:
    """The engine figures as Markdown tables: ratios to traced (and its milliseconds)."""
    names = list(dict.fromkeys(n for row in engines["per_call"] + engines["per_request"] for n in row["engines"]))
    lines = [
        "Per denoiser call: time as a ratio to the traced denoiser (its own time in ms); below 1 is faster.",
        "",
        "| network | batch | threads | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for row in engines["per_call"]:
        cells = [_cell(row["engines"].get(n)) for n in names]
        lines.append(f"| {row['network']} | {row['batch']} | {row['threads']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Per request (`FASARuntime.act` at a fixed step count, batch 1, one thread): the same ratios, and the largest "
        "action difference from the eager module.",
        "",
        "| request | " + " | ".join(names) + " | max abs action difference |",
        "|---|" + "---|" * (len(names) + 1),
    ]
    for row in engines["per_request"]:
        cells = [_cell(row["engines"].get(n)) for n in names]
        worst = max(v["max_abs_action_difference"] for v in row["engines"].values())
        lines.append(f"| {row['network']} {row['sampler']} {row['steps']} | " + " | ".join(cells) + f" | {worst:.1e} |")
    if engines.get("skipped"):
        lines += ["", "Not timed: " + "; ".join(f"{k} ({v})" for k, v in engines["skipped"].items())]
    return "\n".join(lines)


def _cell(entry: dict | None) -> str:
    if entry is None:
        return "-"
    if entry["ratio"] == 1.0 and entry.get("ms") is not None:
        return f"1.00 ({entry['ms']:.2f} ms)"
    return f"{entry['ratio']:.2f}"


def write_readme_block(readme: Path, result: dict, source: Path) -> None:
    """Replace the text between :data:`README_BEGIN` and :data:`README_END` in ``readme`` with the tables."""
    text = Path(readme).read_text()
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"{readme} has no engine-timing markers ({README_BEGIN} ... {README_END})")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    link = Path(os.path.relpath(Path(source).resolve(), Path(readme).resolve().parent)).as_posix()  # from the page
    block = (
        f"{README_BEGIN}\n"
        f"Measured by `{result['command']}` on {result['machine']} ([{source}]({link})), medians of "
        f"{result['engines']['rounds']} interleaved rounds.\n\n{format_engines(result['engines'])}\n{README_END}"
    )
    Path(readme).write_text(head + block + tail)
