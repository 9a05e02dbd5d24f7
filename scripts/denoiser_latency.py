"""Per-call latency at batch 1 of the shipped U-Net against the DiT (and the flow policy's DiT).

One process, one torch thread, the denoisers interleaved call by call so that drift of a
shared machine hits them alike; each is traced and frozen as `fasa eval` samples it
(``DiffusionPolicy.trace_for_inference``). The DiTs are untrained (latency does not depend on
the weights) and built on the shipped policy's shapes.

    PYTHONPATH=src python scripts/denoiser_latency.py [--policy checkpoints/PickCube-v1] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from fasa.provenance import cpu_model, machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=Path("checkpoints/PickCube-v1"))
    parser.add_argument("--calls", type=int, default=200, help="timed calls per denoiser per round")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)

    unet = DiffusionPolicy.load(args.policy)
    base = {k: v for k, v in unet.config.to_dict().items() if k != "extra"}
    policies = {"unet (shipped)": unet}
    for name, fields in {
        "dit (ddpm, sample)": dict(denoiser="dit", prediction_type="sample", sampler="dpm", num_inference_steps=5),
        "dit (flow)": dict(denoiser="dit", objective="flow", sampler="euler", num_inference_steps=10),
    }.items():
        torch.manual_seed(0)
        policies[name] = DiffusionPolicy(DiffusionPolicyConfig(**base | fields)).eval()
    c = unet.config
    sample = torch.randn(1, c.pred_horizon, c.act_dim)
    condition = torch.randn(1, c.global_cond_dim)
    calls = {}
    for name, policy in policies.items():
        policy.trace_for_inference()
        assert policy.traced, f"{name} did not trace"
        timestep = torch.tensor([5], dtype=policy.objective.timestep_dtype)
        calls[name] = (policy._traced, timestep)
    times: dict[str, list[float]] = {name: [] for name in policies}
    with torch.inference_mode():
        for fn, timestep in calls.values():  # warm-up: TorchScript optimizes on the first runs
            for _ in range(20):
                fn(sample, timestep, condition)
        for _ in range(args.rounds):
            for name, (fn, timestep) in calls.items():
                start = time.perf_counter()
                for _ in range(args.calls):
                    fn(sample, timestep, condition)
                times[name].append((time.perf_counter() - start) / args.calls * 1e3)
    reference = statistics.median(times["unet (shipped)"])
    result = {
        "machine": f"{machine()}, {cpu_model()}",
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "policy": str(args.policy),
        "torch_threads": torch.get_num_threads(),
        "calls_per_round": args.calls,
        "rounds": args.rounds,
        "denoisers": {
            name: {
                "class": type(policy.denoiser).__name__,
                "params_m": round(sum(p.numel() for p in policy.denoiser.parameters()) / 1e6, 3),
                "median_ms_per_call": round(statistics.median(times[name]), 4),
                "min_ms_per_call": round(min(times[name]), 4),
                "ratio_to_unet": round(statistics.median(times[name]) / reference, 3),
            }
            for name, policy in policies.items()
        },
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
