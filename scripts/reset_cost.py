"""What rollout 2 costs per episode: ManiSkill3's reset with the scene rebuilt against a plain reset.

    .venv/bin/python scripts/reset_cost.py [--task PickCube-v1] [--repeats 20]

Interleaved in one process (a shared machine's drift hits both alike); writes
results/reset_cost.json with the medians in seconds and their ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from fasa.envs.maniskill import make_env
from fasa.eval.rollout import reset_episode
from fasa.io import write_json_atomic
from fasa.provenance import cpu_model, machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("results/reset_cost.json"))
    args = parser.parse_args()
    env = make_env(args.task)
    plain, rebuilt = [], []
    for i in range(args.repeats):
        start = time.perf_counter()
        env.reset(seed=1000 + i)
        plain.append(time.perf_counter() - start)
        start = time.perf_counter()
        reset_episode(env, 1000 + i)
        rebuilt.append(time.perf_counter() - start)
    env.close()
    result = {
        "task": args.task,
        "repeats": args.repeats,
        "plain_reset_s": statistics.median(plain),
        "reconfigure_reset_s": statistics.median(rebuilt),
        "ratio": statistics.median(rebuilt) / statistics.median(plain),
        "machine": f"{machine()}, {cpu_model()}",
        "command": "python scripts/reset_cost.py " + f"--task {args.task} --repeats {args.repeats}",
    }
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
