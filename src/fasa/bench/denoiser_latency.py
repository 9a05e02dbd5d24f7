"""`fasa timing-costs denoiser-latency`: per-call latency at batch 1 of the shipped U-Net against the DiT and the
flow policy's DiT, the denoisers interleaved call by call in one process on one torch thread."""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

WARMUP_CALLS = 20
"""Untimed calls of each denoiser first: TorchScript optimizes a traced graph on its first runs."""

DITS = {
    "dit (ddpm, sample)": dict(denoiser="dit", prediction_type="sample", sampler="dpm", num_inference_steps=5),
    "dit (flow)": dict(denoiser="dit", objective="flow", sampler="euler", num_inference_steps=10),
}
"""The DiTs timed beside the shipped U-Net: the config fields that differ from its own (the two DiT classes
`fasa train --policy-class` builds)."""


@dataclass(frozen=True)
class DenoiserLatencyArgs:
    """Per-call latency at batch 1 of the shipped U-Net against the DiT and the flow policy's DiT: one process, one
    torch thread, each denoiser traced and frozen as `fasa eval` samples it, the three timed in turns (--calls
    calls each per round) so that a shared machine's drift hits them alike. The DiTs are untrained (latency does
    not depend on the weights) and built on the --policy's shapes."""

    policy: Path = Path("checkpoints/PickCube-v1")
    """The U-Net checkpoint timed, whose shapes the DiTs are built on."""
    calls: int = 200
    """Timed calls per denoiser per round."""
    rounds: int = 15
    out: Path | None = Path("results/classes/denoiser_latency.json")
    """Where the JSON goes (the committed one: legacy/results/classes/denoiser_latency.json)."""

    def __post_init__(self) -> None:
        from fasa.bench.checks import at_least_one
        from fasa.paths import require_policy

        at_least_one(calls=self.calls, rounds=self.rounds)
        require_policy(self.policy)


def denoiser_latency(args: DenoiserLatencyArgs) -> dict:
    """Median and fastest milliseconds per call of each denoiser over the rounds, and the median's ratio to the
    U-Net's."""
    import torch

    from fasa.bench.checks import machine_line
    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig

    torch.set_num_threads(1)
    unet = DiffusionPolicy.load(args.policy)
    base = {k: v for k, v in unet.config.to_dict().items() if k != "extra"}
    policies = {"unet (shipped)": unet}
    for name, fields in DITS.items():
        torch.manual_seed(0)
        policies[name] = DiffusionPolicy(DiffusionPolicyConfig(**base | fields)).eval()
    c = unet.config
    sample = torch.randn(1, c.pred_horizon, c.act_dim)
    condition = torch.randn(1, c.global_cond_dim)
    calls = {}
    for name, policy in policies.items():
        policy.trace_for_inference()
        if not policy.traced:
            raise RuntimeError(f"{name} did not trace: its latency would not be the one `fasa eval` samples at")
        timestep = torch.tensor([5], dtype=policy.objective.timestep_dtype)
        calls[name] = (policy._traced, timestep)
    times: dict[str, list[float]] = {name: [] for name in policies}
    with torch.inference_mode():
        for fn, timestep in calls.values():
            for _ in range(WARMUP_CALLS):
                fn(sample, timestep, condition)
        for _ in range(args.rounds):
            for name, (fn, timestep) in calls.items():
                start = time.perf_counter()
                for _ in range(args.calls):
                    fn(sample, timestep, condition)
                times[name].append((time.perf_counter() - start) / args.calls * 1e3)
    reference = statistics.median(times["unet (shipped)"])
    return {
        "machine": machine_line(),
        # the machine is shared: its load says how much the figures may be slowed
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
        "command": f"fasa timing-costs denoiser-latency --policy {args.policy} --calls {args.calls} "
        f"--rounds {args.rounds}",
    }


__all__ = ["DITS", "DenoiserLatencyArgs", "denoiser_latency"]
