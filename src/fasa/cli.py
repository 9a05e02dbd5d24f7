"""The ``fasa`` command line: ``fasa --help`` lists the subcommands, ``fasa CMD --help`` explains each."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from fasa.config import MODES


@dataclass(frozen=True)
class BenchArgs:
    """The main job: the shipped PickCube policy in ManiSkill3, baseline (100 DDPM steps) against FASA.

    Without a shipped checkpoint (or with --synthetic) it replays the controller over a
    synthetic grasp episode instead and prints each mode's step schedule.
    """

    task: str = "PickCube-v1"
    episodes: int = 20
    """Paired episodes per mode (env seeds 1000, 1001, ...)."""
    modes: tuple[str, ...] = ("baseline", "fasa")
    workers: int = 2
    """Episodes at once (one process each)."""
    out: Path | None = None
    """Result folder; default runs/bench/TASK-<time>."""
    synthetic: bool = False
    """Only replay the controller over a synthetic trace (no simulator, no policy)."""
    base_steps: int = 100
    """K for the synthetic schedule."""


@dataclass(frozen=True)
class DataArgs:
    """Generate motion-planned demonstrations and convert them to pd_ee_delta_pos / state (or rgb)."""

    tasks: tuple[str, ...] = ("PickCube-v1",)
    """ManiSkill3 env ids (PickCube-v1, PushCube-v1, StackCube-v1)."""
    num_demos: int = 100
    """Successful motion plans per task (ManiSkill3's DP baseline uses 100)."""
    root: Path = Path("data/demos")
    """Where demonstrations go (ROOT/TASK); finished sets are reused."""
    start_seed: int = 0
    """First environment seed of the planner (evaluation seeds start at 1000)."""
    obs_mode: str = "state"
    """state, or rgb: the state set's plans converted again with the camera rendered
    (needs the state set first, which is made when missing); goes to ROOT/TASK/rgbSIZE."""
    image_size: int = 64
    """Camera width and height of rgb demonstrations."""


@dataclass(frozen=True)
class TimingArgs:
    """Measure the controller's decision time and the samplers' per-step overhead; write JSON."""

    out: Path = Path("results/timing.json")
    num_steps: int = 20
    repeats: int = 15
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""


def bench(args: BenchArgs) -> None:
    from fasa.bench.evaluate import EvalArgs, default_policy_path, evaluate

    if args.synthetic or not (default_policy_path(args.task) / "model.safetensors").exists():
        if not args.synthetic:
            print(f"no shipped policy for {args.task}: showing the controller on a synthetic trace\n")
        synthetic_schedule(args.base_steps)
        return
    import time

    out = args.out or Path("runs/bench") / f"{args.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    evaluate(EvalArgs(task=args.task, modes=args.modes, episodes=args.episodes, out=out, workers=args.workers))
    print(f"\nper-episode traces and summary.json in {out}")


def synthetic_schedule(base_steps: int, modes: tuple[str, ...] = MODES) -> None:
    from fasa.bench.trace import schedules

    rows = schedules(base_steps, modes)
    width = max(len(m) for m in modes) + 2
    print(f"FASA step schedule on a synthetic grasp episode (K = {base_steps})\n")
    header = f"{'req':>3} {'phase':<6} {'alpha':>6} {'motion':>6} " + "".join(f"{m:>{width}}" for m in modes)
    print(header)
    print("-" * len(header))
    for row in rows:
        full = row.decisions[modes[0]]
        print(
            f"{row.request:>3} {row.phase:<6} {full.alpha:>6.2f} {full.motion_index:>6.2f} "
            + "".join(f"{row.decisions[m].steps:>{width}}" for m in modes)
        )
    print("-" * len(header))
    means = {m: sum(r.decisions[m].steps for r in rows) / len(rows) for m in modes}
    print(f"{'mean steps':<25}" + "".join(f"{means[m]:>{width}.1f}" for m in modes))
    print(f"{'step ratio vs K':<25}" + "".join(f"{base_steps / means[m]:>{width}.2f}" for m in modes))


def data(args: DataArgs) -> None:
    from fasa.data.demos import generate_demos, generate_rgb_demos

    if args.obs_mode not in ("state", "rgb"):
        raise SystemExit(f"--obs-mode must be state or rgb, got {args.obs_mode!r}")
    for task in args.tasks:
        generate_demos(task, args.num_demos, args.root, args.start_seed)
        if args.obs_mode == "rgb":
            generate_rgb_demos(task, args.root, args.image_size)


def timing(args: TimingArgs) -> None:
    import os
    import platform

    from fasa.bench.timing import controller_decision_us, sampler_overhead

    result = {
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, {os.cpu_count()} cores",
        "command": "fasa timing " + " ".join(sys.argv[2:]),
        "controller": controller_decision_us(),
        "sampler": sampler_overhead(args.num_steps, args.repeats, args.threads),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


def main(argv: list[str] | None = None) -> None:
    from fasa.bench.evaluate import EvalArgs, evaluate
    from fasa.bench.report import ReportArgs, report
    from fasa.ship import ShipArgs, ship
    from fasa.train import TrainArgs
    from fasa.train import main as train

    commands = {
        "bench": (bench, BenchArgs),
        "data": (data, DataArgs),
        "eval": (evaluate, EvalArgs),
        "train": (train, TrainArgs),
        "report": (report, ReportArgs),
        "ship": (ship, ShipArgs),
        "timing": (timing, TimingArgs),
    }
    args = tyro.extras.subcommand_cli_from_dict(
        {name: cls for name, (_, cls) in commands.items()}, args=argv, prog="fasa", description=__doc__
    )
    for run, cls in commands.values():
        if isinstance(args, cls):
            run(args)
            return


if __name__ == "__main__":
    main()
