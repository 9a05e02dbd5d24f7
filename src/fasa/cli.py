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
    """Run the FASA controller over a synthetic grasp episode and print each mode's step schedule.

    (The simulator benchmark of the evaluation issue will take this command over.)
    """

    base_steps: int = 100
    """K, the fixed step count of the baseline policy."""
    modes: tuple[str, ...] = MODES
    """Controller modes to compare."""
    seed: int = 0
    """Seed of the synthetic feedback trace."""
    contact_threshold: float | None = None
    """Contact-aware force cosine (newtons); None is the paper's plain cosine."""


@dataclass(frozen=True)
class DataArgs:
    """Generate motion-planned demonstrations and convert them to pd_ee_delta_pos / state."""

    tasks: tuple[str, ...] = ("PickCube-v1",)
    """ManiSkill3 env ids (PickCube-v1, PushCube-v1, StackCube-v1)."""
    num_demos: int = 100
    """Successful motion plans per task (ManiSkill3's DP baseline uses 100)."""
    root: Path = Path("data/demos")
    """Where demonstrations go (ROOT/TASK); finished sets are reused."""
    start_seed: int = 0
    """First environment seed of the planner (evaluation seeds start at 1000)."""


@dataclass(frozen=True)
class TimingArgs:
    """Measure the controller's decision time and the samplers' per-step overhead; write JSON."""

    out: Path = Path("results/timing.json")
    num_steps: int = 20
    repeats: int = 15
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""


def bench(args: BenchArgs) -> None:
    from fasa.bench.trace import schedules

    bad = [m for m in args.modes if m not in MODES]
    if bad:
        raise SystemExit(f"unknown mode(s) {bad}; choose from {MODES}")
    rows = schedules(args.base_steps, args.modes, args.seed, contact_threshold=args.contact_threshold)
    width = max(len(m) for m in args.modes) + 2
    print(f"FASA step schedule on a synthetic grasp episode (K = {args.base_steps})\n")
    header = f"{'req':>3} {'phase':<6} {'alpha':>6} {'motion':>6} " + "".join(f"{m:>{width}}" for m in args.modes)
    print(header)
    print("-" * len(header))
    for row in rows:
        full = row.decisions[args.modes[0]]
        print(
            f"{row.request:>3} {row.phase:<6} {full.alpha:>6.2f} {full.motion_index:>6.2f} "
            + "".join(f"{row.decisions[m].steps:>{width}}" for m in args.modes)
        )
    print("-" * len(header))
    means = {m: sum(r.decisions[m].steps for r in rows) / len(rows) for m in args.modes}
    print(f"{'mean steps':<25}" + "".join(f"{means[m]:>{width}.1f}" for m in args.modes))
    print(f"{'step ratio vs K':<25}" + "".join(f"{args.base_steps / means[m]:>{width}.2f}" for m in args.modes))


def data(args: DataArgs) -> None:
    from fasa.data.demos import generate_demos

    for task in args.tasks:
        generate_demos(task, args.num_demos, args.root, args.start_seed)


def timing(args: TimingArgs) -> None:
    import platform

    from fasa.bench.timing import controller_decision_us, sampler_overhead

    result = {
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, {__import__('os').cpu_count()} cores",
        "command": "fasa timing " + " ".join(sys.argv[2:]),
        "controller": controller_decision_us(),
        "sampler": sampler_overhead(args.num_steps, args.repeats, args.threads),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


def main(argv: list[str] | None = None) -> None:
    from fasa.bench.evaluate import EvalArgs, evaluate
    from fasa.train import TrainArgs
    from fasa.train import main as train

    commands = {
        "bench": (bench, BenchArgs),
        "data": (data, DataArgs),
        "eval": (evaluate, EvalArgs),
        "train": (train, TrainArgs),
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
