"""What a camera policy's episode pays for its frames: one ManiSkill3 env step with the 64x64 camera
rendered on the CPU against the same step with state observations only.

    .venv/bin/python scripts/render_cost.py [--task PickCube-v1] [--image-size 64] [--steps 100]

The two envs step alternately in one process (a shared machine's drift hits both alike), with the
same zero action from the same seed; writes results/classes/render_cost.json with the median
milliseconds per step and their ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from fasa.envs.maniskill import make_env
from fasa.io import write_json_atomic
from fasa.provenance import cpu_model, machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("results/classes/render_cost.json"))
    args = parser.parse_args()
    envs = {"rgb": make_env(args.task, obs_mode="rgb", image_size=args.image_size), "state": make_env(args.task)}
    times: dict[str, list[float]] = {name: [] for name in envs}
    for env in envs.values():
        env.reset(seed=1000, options={"reconfigure": True})
    action = np.zeros(envs["state"].action_space.shape, dtype=np.float32)
    for _ in range(args.steps):
        for name, env in envs.items():
            start = time.perf_counter()
            env.step(action)
            times[name].append(time.perf_counter() - start)
    for env in envs.values():
        env.close()
    rgb, state = (1000 * statistics.median(times[name]) for name in ("rgb", "state"))
    result = {
        "task": args.task,
        "image_size": args.image_size,
        "steps": args.steps,
        "rgb_step_ms": round(rgb, 2),
        "state_step_ms": round(state, 2),
        "ratio": round(rgb / state, 1),
        "machine": f"{machine()}, {cpu_model()}",
        "command": "python scripts/render_cost.py "
        f"--task {args.task} --image-size {args.image_size} --steps {args.steps}",
    }
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
