"""Which pair of denoiser evaluations makes a useful probe signal, measured offline on the calibration
demonstrations (data/demos-calibrate, never evaluated; `fasa sweep experiments/calibrate.toml` makes them).

For every recorded request: 1 - cos between the two clean chunks (x0) predicted (a) by ProbeFlow's pair
transferred to DDIM, a two-step "trailing" run (the noisiest timestep on the noise, then the midpoint),
and (b) by the first two evaluations of the policy's own DDIM run at the probe's floor (what fasa.probe
uses); and how far the chunk at N steps ends from the K = 16 one (mean |a_N - a_16|), same noise. A useful
signal is large where few steps deviate most: its Spearman correlation with the deviation should be positive.

    .venv/bin/python scripts/probe_signal.py [--floor 4] [--checkpoints legacy/checkpoints]
        [--out legacy/results/knee/probe_signal.json]

The defaults remake the committed file, which measured the first-recipe U-Nets (retired to legacy/, see
legacy/README.md). A measurement of the shipped ones names them: `--checkpoints checkpoints --out
results/knee/probe_signal.json`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from fasa.eval.calibrate import load_recorded, request_observations
from fasa.eval.rollout import request_seed
from fasa.io import write_json_atomic
from fasa.policies.diffusion_policy import DiffusionPolicy
from fasa.probe import cosine_of
from fasa.sampling import DiffusersSampler, initial_noise

TASKS = ("PickCube-v1", "PushCube-v1", "StackCube-v1")
DEVIATION_STEPS = (3, 4, 6)


def measure(task: str, floor: int, checkpoints: Path) -> dict:
    from diffusers import DDIMScheduler

    policy = DiffusionPolicy.load(checkpoints / task)
    policy.use_sampler("ddim", 16)
    policy.trace_for_inference()
    denoiser = policy._traced or policy.denoiser
    trailing = DiffusersSampler(
        DDIMScheduler.from_config({**policy.sampler.scheduler_config, "timestep_spacing": "trailing"})
    )
    episodes, _ = load_recorded(Path("data/demos-calibrate") / task)
    c = policy.config
    signals = {"noisiest_pair": [], "floor_pair": []}
    deviation = {n: [] for n in DEVIATION_STEPS}
    for episode in episodes:
        for request, stack in enumerate(request_observations(episode.observations, c.obs_horizon, c.act_horizon)):
            encoding = policy.encode(stack)
            seed = request_seed(episode.seed, request)
            noise = initial_noise((1, c.pred_horizon, c.act_dim), torch.Generator().manual_seed(seed))
            first, second = trailing.probe(denoiser, noise, 2, condition=encoding.condition)
            signals["noisiest_pair"].append(1 - cosine_of(first, second))
            first, second = policy.sampler.probe(denoiser, noise, floor, condition=encoding.condition)
            signals["floor_pair"].append(1 - cosine_of(first, second))
            full = policy.generate(encoding, 16, torch.Generator().manual_seed(seed))
            for n in DEVIATION_STEPS:
                chunk = policy.generate(encoding, n, torch.Generator().manual_seed(seed))
                deviation[n].append(float(np.abs(chunk - full).mean()))
    return {
        "requests": len(deviation[DEVIATION_STEPS[0]]),
        "spearman_vs_deviation": {
            name: {f"static-{n}": float(spearmanr(values, deviation[n])[0]) for n in DEVIATION_STEPS}
            for name, values in signals.items()
        },
        "median_1_minus_cos": {name: float(np.median(values)) for name, values in signals.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--floor", type=int, default=4)
    parser.add_argument(
        "--checkpoints", type=Path, default=Path("legacy/checkpoints"), help="folder with one checkpoint per task"
    )
    parser.add_argument("--out", type=Path, default=Path("legacy/results/knee/probe_signal.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    result = {
        "floor": args.floor,
        "sampler": "ddim",
        "base_steps": 16,
        "tasks": {t: measure(t, args.floor, args.checkpoints) for t in TASKS},
    }
    write_json_atomic(args.out, result)
    for task, row in result["tasks"].items():
        print(task, row["spearman_vs_deviation"])


if __name__ == "__main__":
    main()
