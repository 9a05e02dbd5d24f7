"""`fasa timing-costs ray-scaling`: the wall time of the same `fasa eval --backend ray` run on a local Ray
instance of 1 and then 2 CPUs, each run a `fasa eval` process of its own in a temporary folder (only the timing
is kept)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError

MODES = ("baseline", "fasa")
SAMPLER = "ddim"
BASE_STEPS = 8
WORKERS = (1, 2)
"""Ray actors (and CPUs of the local Ray instance, one torch thread each) of the two runs compared."""


@dataclass(frozen=True)
class RayScalingArgs:
    """How `fasa eval --backend ray` scales from 1 to 2 CPUs of this machine: the same paired episodes (baseline
    and fasa, DDIM at K = 8) run on a local Ray instance of 1 and then 2 CPUs, each run its own `fasa eval`
    process (Ray's start-up included, as a user pays it), and the wall time of each written with their ratio.
    Run it on an otherwise idle machine: other jobs on the cores make a scaling figure meaningless."""

    task: str = "PickCube-v1"
    """The task evaluated (any that `fasa eval --task` takes)."""
    policy: Path | None = None
    """The checkpoint evaluated; default the shipped checkpoints/TASK."""
    episodes: int = 10
    """Paired episodes per mode (each run evaluates this many of each of baseline and fasa)."""
    out: Path | None = Path("results/ray/scaling.json")
    """Where the JSON goes (the committed one, on the first-recipe U-Net: legacy/results/ray/scaling.json)."""

    def __post_init__(self) -> None:
        from fasa.bench.checks import at_least_one
        from fasa.envs.registry import check_task
        from fasa.paths import default_policy_dir

        object.__setattr__(self, "task", check_task(self.task))
        at_least_one(episodes=self.episodes)
        object.__setattr__(self, "policy", self.policy or default_policy_dir(self.task))
        self.eval_args(WORKERS[-1])  # fasa eval's own checks (the policy, the sampler on it), before any run

    def eval_argv(self, workers: int, out: Path) -> list[str]:
        """The `fasa eval` command line of the run on ``workers`` CPUs, writing into ``out``."""
        return [
            "eval",
            "--task",
            self.task,
            "--policy",
            str(self.policy),
            "--sampler",
            SAMPLER,
            "--base-steps",
            str(BASE_STEPS),
            "--episodes",
            str(self.episodes),
            "--modes",
            *MODES,
            "--backend",
            "ray",
            "--workers",
            str(workers),
            "--out",
            str(out),
        ]

    def eval_args(self, workers: int):
        from fasa.eval.args import EvalArgs

        return EvalArgs(
            task=self.task,
            policy=self.policy,
            sampler=SAMPLER,
            base_steps=BASE_STEPS,
            episodes=self.episodes,
            modes=MODES,
            backend="ray",
            workers=workers,
        )


def _run_eval(argv: list[str]) -> float:
    """Seconds ``python -m fasa ARGV`` took; a run that fails is one line ending in its stderr (a UsageError where
    the child refused its arguments, a RuntimeError where it failed while running)."""
    env = dict(os.environ)
    # a cluster named by $RAY_ADDRESS would have its own CPUs: the figure is this machine's local instance
    env.pop("RAY_ADDRESS", None)
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "fasa", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env
    )
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        last = next((line for line in reversed(result.stderr.splitlines()) if line.strip()), "no output")
        # exit 2 is the child's own one-line usage error; anything else failed while it ran
        error = UsageError if result.returncode == 2 else RuntimeError
        raise error(f"`fasa {' '.join(argv)}` exited {result.returncode}: {last.strip()}")
    return seconds


def ray_scaling(args: RayScalingArgs) -> dict:
    """The wall seconds of the runs on 1 and 2 CPUs, the first over the second, and the load average after."""
    from fasa.bench.checks import machine_line

    rows: dict = {}
    with tempfile.TemporaryDirectory(prefix="fasa-ray-scaling-") as folder:
        for workers in WORKERS:
            seconds = _run_eval(args.eval_argv(workers, Path(folder) / f"workers-{workers}"))
            rows[f"{workers}_cpu"] = {"wall_s": round(seconds, 1)}
    rows["ratio_1_over_2"] = round(rows["1_cpu"]["wall_s"] / rows["2_cpu"]["wall_s"], 2)
    rows["load_average_after"] = list(os.getloadavg())
    rows["machine"] = machine_line()
    rows["command"] = (
        f"fasa timing-costs ray-scaling --task {args.task} --policy {args.policy} --episodes {args.episodes}"
    )
    return rows


__all__ = ["RayScalingArgs", "ray_scaling"]
