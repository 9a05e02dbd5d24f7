"""The ``fasa`` command line: ``fasa --help`` lists the subcommands, ``fasa CMD --help`` explains each.

Importing this module loads no torch: each command imports its heavy parts when it runs.
A user's mistake (an unknown task, a missing policy, a bad option) prints one line naming
it and exits with status 2.
"""

from __future__ import annotations

import sys

import tyro

# the commands that lived here before they moved beside their libraries: importable from here as before
from fasa.adapters.lerobot_export_command import ExportLeRobotArgs, export_lerobot
from fasa.bench.command import (
    SWEEPS,
    SYNTHETIC_MODES,
    SYNTHETIC_STEPS,
    TUNED_SCHEDULE,
    BenchArgs,
    BenchPlan,
    bench,
    bench_modes,
    bench_plan,
    describe_schedule,
    synthetic_schedule,
    tuned_schedule_file,
)
from fasa.bench.timing_command import TimingArgs, timing
from fasa.data.commands import DataArgs, data
from fasa.errors import UsageError


def _nested() -> dict[str, tuple[str, ...]]:
    """The commands with subcommands of their own, and those names."""
    from fasa.bench.costs import SUBCOMMANDS

    return {"timing-costs": SUBCOMMANDS}


def _commands() -> dict:
    from fasa.bench.costs import TimingCostsArgs, timing_costs
    from fasa.eval.calibrate import CalibrateArgs, calibrate
    from fasa.eval.evaluate import EvalArgs, evaluate
    from fasa.eval.sweep import SweepArgs, sweep
    from fasa.eval.tune import TuneArgs, tune
    from fasa.policies.diffusion_policy.distill_args import DistillArgs
    from fasa.reporting.args import ReportArgs
    from fasa.reporting.build import report
    from fasa.serve.loadtest.record_command import LoadtestRecordArgs, loadtest_record
    from fasa.serve.loadtest_command import LoadtestArgs, loadtest
    from fasa.serve.serve_command import ServeArgs, serve
    from fasa.ship import ShipArgs, ship
    from fasa.train import TrainArgs

    def train(args):
        from fasa.train import main as run_training

        return run_training(args)

    def distill(args):
        from fasa.policies.diffusion_policy.distill import main as run_distillation

        return run_distillation(args)

    return {
        "bench": (bench, BenchArgs),
        "calibrate": (calibrate, CalibrateArgs),
        "data": (data, DataArgs),
        "distill": (distill, DistillArgs),
        "eval": (evaluate, EvalArgs),
        "export-lerobot": (export_lerobot, ExportLeRobotArgs),
        "train": (train, TrainArgs),
        "report": (report, ReportArgs),
        "serve": (serve, ServeArgs),
        "loadtest": (loadtest, LoadtestArgs),
        "loadtest-record": (loadtest_record, LoadtestRecordArgs),
        "ship": (ship, ShipArgs),
        "sweep": (sweep, SweepArgs),
        "timing": (timing, TimingArgs),
        "timing-costs": (timing_costs, TimingCostsArgs),
        "tune": (tune, TuneArgs),
    }


def check_subcommand(argv: list[str], names: list[str], nested: dict[str, tuple[str, ...]] | None = None) -> None:
    """The first argument that is not an option must name a subcommand, whatever follows it: tyro would print
    the top-level help and exit 0 for `fasa nosuch --help`, and a boxed message for `fasa nosuch`. The same for
    the next one after a command of ``nested`` (command -> its subcommands: `fasa timing-costs nosuch`)."""
    words = [a for a in argv if not a.startswith("-")]
    given = words[0] if words else None
    if given is None:
        if not any(a in ("-h", "--help") for a in argv):
            raise UsageError(f"a subcommand is needed: one of {', '.join(names)} (fasa --help lists them)")
    elif given not in names:
        raise UsageError(f"unknown subcommand {given!r}; the subcommands are {', '.join(names)}")
    elif nested and given in nested:
        inner = nested[given]
        if len(words) < 2:
            if not any(a in ("-h", "--help") for a in argv):
                raise UsageError(f"fasa {given} needs one of {', '.join(inner)} (fasa {given} --help lists them)")
        elif words[1] not in inner:
            raise UsageError(f"fasa {given}: unknown subcommand {words[1]!r}; its subcommands are {', '.join(inner)}")


def main(argv: list[str] | None = None) -> None:
    commands = _commands()
    try:
        check_subcommand(sys.argv[1:] if argv is None else list(argv), list(commands), _nested())
        args = tyro.extras.subcommand_cli_from_dict(
            {name: cls for name, (_, cls) in commands.items()}, args=argv, prog="fasa", description=__doc__
        )
        for run, cls in commands.values():
            if isinstance(args, cls):
                run(args)
                return
    except UsageError as error:
        print(f"fasa: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


__all__ = [
    "SWEEPS",
    "SYNTHETIC_MODES",
    "SYNTHETIC_STEPS",
    "TUNED_SCHEDULE",
    "BenchArgs",
    "BenchPlan",
    "DataArgs",
    "ExportLeRobotArgs",
    "TimingArgs",
    "bench",
    "bench_modes",
    "bench_plan",
    "check_subcommand",
    "data",
    "describe_schedule",
    "export_lerobot",
    "main",
    "synthetic_schedule",
    "timing",
    "tuned_schedule_file",
]


if __name__ == "__main__":
    main()
