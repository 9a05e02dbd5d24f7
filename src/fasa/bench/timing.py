"""Micro-benchmarks: the controller's decision time and the samplers' per-step overhead.

Speed on a shared machine is noisy: each figure is the median of many repetitions, and
the sampler overhead is measured as a difference of interleaved runs in one process.
"""

from __future__ import annotations

import statistics
import time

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
