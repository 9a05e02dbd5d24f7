"""Record the episodes `fasa loadtest` replays: demonstrations re-run in ManiSkill3, with forces.

    fasa data --tasks PickCube-v1 --num-demos 10 --root data/demos-calibrate
    python scripts/record_serve_episodes.py [--task PickCube-v1] [--demos DIR] [--out FILE]

The motion-planned demonstrations (`fasa data`) record observations but no contact forces, so
their actions are replayed open-loop in the simulator, one request every act_horizon steps of
the shipped policy, keeping each request's observation window and finger forces
(fasa.serve.loadtest.record_episodes). Writes results/serve/episodes/TASK.npz by default.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fasa.io import read_json_object
from fasa.paths import default_policy_dir, require_policy
from fasa.serve.loadtest import load_episodes, record_episodes, save_episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--demos", type=Path, help="a `fasa data` folder (default data/demos-calibrate/TASK)")
    parser.add_argument("--episodes", type=int, default=None, help="at most this many demonstrations")
    parser.add_argument("--out", type=Path, help="default results/serve/episodes/TASK.npz")
    args = parser.parse_args()
    policy = require_policy(default_policy_dir(args.task))
    config = read_json_object(policy / "config.json")["config"]
    demos = args.demos or Path("data/demos-calibrate") / args.task
    episodes, meta = record_episodes(demos, args.task, config["obs_horizon"], config["act_horizon"], args.episodes)
    out = args.out or Path("results/serve/episodes") / f"{args.task}.npz"
    save_episodes(out, episodes, meta)
    loaded, _ = load_episodes(out)
    print(
        f"{len(loaded)} episodes, {meta['requests']} requests ({meta['replay_successes']} replays succeeded) -> {out}"
    )


if __name__ == "__main__":
    main()
