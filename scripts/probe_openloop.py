"""Open-loop fit of trained policies on their own training windows (a diagnostic, not a benchmark).

For 40 random (demo, step) windows of a task's demonstrations, each policy predicts the next 8
actions from the demo's own observations (fixed noise); the mean absolute difference to the
demo's actions says how well it fits the data it was trained on, apart from any closed-loop
drift. Without arguments: PickCube-v1's first-recipe state U-Net (legacy/checkpoints/PickCube-v1, whose
frozen denoiser the camera policies were trained on) and camera U-Nets at DDIM-16, written to
legacy/results/probe/PickCube-v1-openloop.json (which names the state one by its path then,
checkpoints/PickCube-v1). With --task and policy folders: each policy at its own sampler and K
(state policies), written to results/probe/TASK-openloop.json.

    .venv/bin/python scripts/probe_openloop.py
    .venv/bin/python scripts/probe_openloop.py --task StackCube-v1 checkpoints/StackCube-v1 checkpoints/StackCube-v1-dit
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from fasa.data.demos import demo_dir, load_demos, load_rgb_demos, rgb_demo_dir
from fasa.policies.diffusion_policy import DiffusionPolicy

POLICIES = {
    "state (legacy/checkpoints/PickCube-v1)": "legacy/checkpoints/PickCube-v1",
    "rgb64, first run": "runs/train/PickCube-v1-rgb64-first/policy",
    "rgb64, privileged head": "runs/train/PickCube-v1-rgb64/policy",
}


def windows_of(actions: list[np.ndarray]) -> list[tuple[int, int]]:
    rng = np.random.default_rng(0)
    windows = []
    for _ in range(40):
        e = int(rng.integers(len(actions)))
        windows.append((e, int(rng.integers(1, len(actions[e]) - 8))))
    return windows


def errors_of(policy: DiffusionPolicy, steps: int, windows, observe, actions) -> dict:
    values = []
    for e, t in windows:
        chunk = policy.generate(policy.encode(observe(e, t)), steps, torch.Generator().manual_seed(0))
        values.append(float(np.abs(chunk - actions[e][t : t + 8]).mean()))
    return {"mean_abs_error": round(float(np.mean(values)), 4), "median": round(float(np.median(values)), 4)}


def pickcube_default(root: Path) -> None:
    states, frames, actions, _ = load_rgb_demos(rgb_demo_dir(root, "PickCube-v1", 64))
    flat_states, _, _ = load_demos(demo_dir(root, "PickCube-v1"))
    windows = windows_of(actions)
    errors = {}
    for name, path in POLICIES.items():
        if not Path(path).exists():
            print(f"skipping {name}: {path} not found")
            continue
        policy = DiffusionPolicy.load(path)
        policy.use_sampler("ddim", 16)

        def observe(e, t, images=policy.config.uses_images):
            if images:
                return {"state": states[e][t - 1 : t + 1], "rgb": frames[e][t - 1 : t + 1]}
            return flat_states[e][t - 1 : t + 1]

        errors[name] = errors_of(policy, 16, windows, observe, actions)
        print(name, errors[name])
    out = Path("legacy/results/probe/PickCube-v1-openloop.json")
    out.write_text(json.dumps({"windows": len(windows), "sampler": "ddim-16", "errors": errors}, indent=2) + "\n")


def per_task(root: Path, task: str, folders: list[str]) -> None:
    states, actions, _ = load_demos(demo_dir(root, task))
    windows = windows_of(actions)
    errors = {}
    for folder in folders:
        policy = DiffusionPolicy.load(folder)
        if policy.config.uses_images:
            raise SystemExit(f"{folder}: a camera policy; this mode compares state policies")
        sampler, steps = policy.config.sampler, policy.config.num_inference_steps
        policy.use_sampler(sampler, steps)
        errors[folder] = {"sampler": f"{sampler}-{steps}"} | errors_of(
            policy, steps, windows, lambda e, t: states[e][t - 1 : t + 1], actions
        )
        print(folder, errors[folder])
    out = Path(f"results/probe/{task}-openloop.json")
    out.write_text(
        json.dumps({"windows": len(windows), "sampler": "each policy's own", "errors": errors}, indent=2) + "\n"
    )
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", help="compare these state policies on TASK's demonstrations")
    parser.add_argument("policies", nargs="*", help="policy folders (with --task)")
    parser.add_argument("--demos", type=Path, default=Path("data/demos"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.task is None:
        pickcube_default(args.demos)
    elif not args.policies:
        parser.error("--task needs at least one policy folder")
    else:
        per_task(args.demos, args.task, args.policies)


if __name__ == "__main__":
    main()
