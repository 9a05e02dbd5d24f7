"""Open-loop fit of trained policies on their own training windows (a diagnostic, not a benchmark).

For 40 random (demo, step) windows of PickCube-v1's demonstrations, each policy predicts the
next 8 actions from the demo's own observations (DDIM, 16 steps, fixed noise); the mean
absolute difference to the demo's actions says how well it fits the data it was trained on,
apart from any closed-loop drift. Writes results/probe/PickCube-v1-openloop.json.

    .venv/bin/python scripts/probe_openloop.py
"""

import json
from pathlib import Path

import numpy as np
import torch

from fasa.data.demos import demo_dir, load_demos, load_rgb_demos, rgb_demo_dir
from fasa.policies.diffusion_policy import DiffusionPolicy

POLICIES = {
    "state (checkpoints/PickCube-v1)": "checkpoints/PickCube-v1",
    "rgb64, first run": "runs/train/PickCube-v1-rgb64-first/policy",
    "rgb64, privileged head": "runs/train/PickCube-v1-rgb64/policy",
}


def main() -> None:
    torch.set_num_threads(1)
    root = Path("data/demos")
    states, frames, actions, _ = load_rgb_demos(rgb_demo_dir(root, "PickCube-v1", 64))
    flat_states, _, _ = load_demos(demo_dir(root, "PickCube-v1"))
    rng = np.random.default_rng(0)
    windows = []
    for _ in range(40):
        e = int(rng.integers(len(actions)))
        windows.append((e, int(rng.integers(1, len(actions[e]) - 8))))
    errors = {}
    for name, path in POLICIES.items():
        if not Path(path).exists():
            print(f"skipping {name}: {path} not found")
            continue
        policy = DiffusionPolicy.load(path)
        policy.use_sampler("ddim", 16)
        values = []
        for e, t in windows:
            if policy.config.uses_images:
                obs = {"state": states[e][t - 1 : t + 1], "rgb": frames[e][t - 1 : t + 1]}
            else:
                obs = flat_states[e][t - 1 : t + 1]
            chunk = policy.generate(policy.encode(obs), 16, torch.Generator().manual_seed(0))
            values.append(float(np.abs(chunk - actions[e][t : t + 8]).mean()))
        errors[name] = {
            "mean_abs_error": round(float(np.mean(values)), 4),
            "median": round(float(np.median(values)), 4),
        }
        print(name, errors[name])
    out = Path("results/probe/PickCube-v1-openloop.json")
    out.write_text(json.dumps({"windows": len(windows), "sampler": "ddim-16", "errors": errors}, indent=2) + "\n")


if __name__ == "__main__":
    main()
