"""The `fasa loadtest-record` command: the recording `fasa loadtest --episodes` replays, made in the simulator from
`fasa data` demonstrations (:func:`fasa.serve.loadtest.recording.record_episodes`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError

DEFAULT_DEMOS = Path("data/demos-calibrate")
"""The demonstrations' root by default: those `fasa calibrate` reads, not the ones the policy was trained on."""


@dataclass(frozen=True)
class LoadtestRecordArgs:
    """Record the episodes `fasa loadtest` replays: demonstrations re-run in ManiSkill3, with finger forces.

    The motion-planned demonstrations (`fasa data --tasks TASK --root data/demos-calibrate`) record observations
    but no contact forces, so their actions are replayed open-loop in the simulator from each one's env seed, one
    request every act_horizon steps of the task's shipped policy, keeping each request's observation window
    (obs_horizon frames) and the fingers' contact forces. Writes one npz that `fasa loadtest --episodes` reads.
    """

    task: str = "PickCube-v1"
    """A ManiSkill3 task; its shipped policy (checkpoints/TASK) gives obs_horizon and act_horizon."""
    demos: Path | None = None
    """A `fasa data` folder of TASK's demonstrations; default data/demos-calibrate/TASK."""
    episodes: int | None = None
    """At most this many demonstrations (default all that succeeded)."""
    out: Path | None = None
    """The recording; default results/serve/episodes/TASK.npz (`fasa loadtest`'s default reads PickCube-v1's)."""

    def __post_init__(self) -> None:
        from fasa.envs.maniskill import task_spec
        from fasa.paths import default_policy_dir, require_policy, where_looked

        task_spec(self.task)
        if self.episodes is not None and self.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {self.episodes}")
        require_policy(default_policy_dir(self.task), where_looked(self.task))

    @property
    def demos_dir(self) -> Path:
        return self.demos or DEFAULT_DEMOS / self.task

    @property
    def out_path(self) -> Path:
        return self.out or Path("results/serve/episodes") / f"{self.task}.npz"


def loadtest_record(args: LoadtestRecordArgs) -> dict:
    """Record, save and read back the episodes; returns the recording's metadata."""
    from fasa.io import read_json_object
    from fasa.paths import default_policy_dir
    from fasa.serve.loadtest.recording import load_episodes, record_episodes, save_episodes

    config = read_json_object(default_policy_dir(args.task) / "config.json")["config"]
    episodes, meta = record_episodes(
        args.demos_dir, args.task, config["obs_horizon"], config["act_horizon"], args.episodes
    )
    command = f"fasa loadtest-record --task {args.task} --demos {args.demos_dir}"
    if args.episodes is not None:
        command += f" --episodes {args.episodes}"
    meta["command"] = f"{command} --out {args.out_path}"
    save_episodes(args.out_path, episodes, meta)
    loaded, _ = load_episodes(args.out_path)  # what a load test will read, not what was meant to be written
    print(
        f"{len(loaded)} episodes, {meta['requests']} requests ({meta['replay_successes']} replays succeeded) "
        f"-> {args.out_path}"
    )
    return meta


__all__ = ["DEFAULT_DEMOS", "LoadtestRecordArgs", "loadtest_record"]
