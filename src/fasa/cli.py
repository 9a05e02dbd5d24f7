"""The ``fasa`` command line: ``fasa --help`` lists the subcommands, ``fasa CMD --help`` explains each.

Importing this module loads no torch: each command imports its heavy parts when it runs.
A user's mistake (an unknown task, a missing policy, a bad option) prints one line naming
it and exits with status 2.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import tyro

from fasa.errors import UsageError
from fasa.modes import check_modes, mode_config, parse_mode

if TYPE_CHECKING:
    from fasa.tuning.schedule import Schedule

SYNTHETIC_MODES = ("fasa", "range-only", "step-only", "baseline")


@dataclass(frozen=True)
class BenchArgs:
    """The main job: the shipped PickCube policy in ManiSkill3 under the schedule `fasa tune` chose for it
    (the committed results/tune/TASK-ddim-16/schedule.json, DDIM with K = 16), against the fixed-K baseline on the
    same paired episodes, after the evidence the search left in that file (the schedule, its step ratio, its paired
    success difference with the always-valid lower bound, the episodes the search spent).

    Where no tuned schedule fits (none for the task, or another --sampler or --base-steps than it was tuned on),
    one line says so and it runs the baseline, FASA and the fastest schedules that kept the baseline's success in
    the committed below-the-knee sweeps (results/knee/TASK-SAMPLER-K) instead.

    With --synthetic it replays the controller over a synthetic grasp episode instead (no
    simulator, no policy) and prints each mode's step schedule.
    """

    task: str = "PickCube-v1"
    episodes: int = 20
    """Paired episodes per mode (env seeds 1000, 1001, ...)."""
    modes: tuple[str, ...] | None = None
    """Evaluation modes (as `fasa eval --modes`). Default: baseline and the tuned schedule (schedule:PATH), else
    baseline, fasa and the sweeps' fastest kept-success static and adaptive schedules; with --synthetic, fasa, its
    ablations and baseline."""
    workers: int = 2
    """Episodes at once (one process each)."""
    out: Path | None = None
    """Result folder; default runs/bench/TASK-<time>."""
    synthetic: bool = False
    """Only replay the controller over a synthetic trace (no simulator, no policy)."""
    schedule: Path | None = None
    """A schedule.json of `fasa tune` to bench; default the committed results/tune/TASK-ddim-16/schedule.json
    (a file given here must fit: it is refused in one line otherwise)."""
    sampler: str | None = None
    """ddim, ddpm or dpm; default the tuned schedule's (ddim), else the policy's own, as every command
    (fasa.policies.loading; once ddim whatever the schedule)."""
    base_steps: int | None = None
    """K, the baseline's steps; default the tuned schedule's (16), else the rule's (the policy's own K with its
    own sampler, else 100 for ddpm and 16 for the others); --synthetic: 16."""
    engine: str | None = None
    """What computes the denoiser calls: eager, traced (the default), onnxruntime, openvino or auto (as `fasa eval`)."""
    device: str = "cpu"
    """cpu, or cuda (a one-line error without a GPU)."""

    def __post_init__(self) -> None:
        from fasa.envs.maniskill import task_spec
        from fasa.policies.diffusion_policy.configuration import SAMPLERS
        from fasa.sampling.options import check_options

        task_spec(self.task)
        check_options(self.engine, self.device)
        if self.modes is not None:
            check_modes(self.modes)
            if self.synthetic and any(parse_mode(m).kind == "static-match" for m in self.modes):
                raise UsageError("--synthetic replays fixed configurations; static-match needs a measured run")
        if self.sampler is not None and self.sampler not in SAMPLERS:
            raise UsageError(f"--sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.episodes < 1 or self.workers < 1 or (self.base_steps is not None and self.base_steps < 1):
            raise UsageError(
                f"--episodes, --workers and --base-steps must be >= 1, got {self.episodes}, {self.workers}, "
                f"{self.base_steps}"
            )


@dataclass(frozen=True)
class DataArgs:
    """Generate motion-planned demonstrations and convert them to pd_ee_delta_pos / state (or rgb)."""

    tasks: tuple[str, ...] = ("PickCube-v1",)
    """ManiSkill3 env ids (PickCube-v1, PushCube-v1, StackCube-v1), motion-planned, or Meta-World MT10 tasks
    (pick-place-v3, ...), from their scripted experts; a suite name (MT10) stands for its tasks."""
    suite: str | None = None
    """A suite whose tasks to make instead of --tasks (MT10: Meta-World's ten)."""
    num_demos: int = 100
    """Successful demonstrations per task (ManiSkill3's DP baseline uses 100)."""
    root: Path = Path("data/demos")
    """Where demonstrations go (ROOT/TASK); finished sets are reused."""
    start_seed: int = 0
    """First environment seed of the planner (evaluation seeds start at 1000)."""
    obs_mode: str = "state"
    """state, or rgb: the state set's plans converted again with the camera rendered
    (needs the state set first, which is made when missing); goes to ROOT/TASK/rgbSIZE."""
    image_size: int = 64
    """Camera width and height of rgb demonstrations."""

    def __post_init__(self) -> None:
        from fasa.envs.registry import SUITES, expand_tasks, task_family

        if self.suite is not None and self.suite not in SUITES:
            raise UsageError(f"unknown suite {self.suite!r}; supported: {sorted(SUITES)}")
        tasks = expand_tasks([self.suite] if self.suite is not None else self.tasks)
        object.__setattr__(self, "tasks", tuple(tasks))
        if self.obs_mode == "rgb" and any(task_family(t) != "maniskill" for t in tasks):
            raise UsageError("--obs-mode rgb is for ManiSkill3 tasks only (Meta-World demonstrations are state)")
        if self.obs_mode not in ("state", "rgb"):
            raise UsageError(f"--obs-mode must be state or rgb, got {self.obs_mode!r}")
        if self.num_demos < 1 or self.start_seed < 0 or self.image_size < 16:
            raise UsageError(
                f"need --num-demos >= 1, --start-seed >= 0 and --image-size >= 16, got {self.num_demos}, "
                f"{self.start_seed}, {self.image_size}"
            )


@dataclass(frozen=True)
class TimingArgs:
    """Measure the controller's decision time, the samplers' per-step overhead, and every engine's denoiser
    call (batch 1 and 8, 1 and 2 threads) and whole request (U-Net DDIM 16 and DPM-Solver++ 5, DiT DPM-Solver++ 5,
    flow Euler 10) on the shipped PickCube policies, in interleaved rounds, as ratios to the traced denoiser;
    write JSON (and with --readme, the README's speed section)."""

    out: Path = Path("results/timing.json")
    num_steps: int = 20
    """Denoising steps per timed sampler call."""
    repeats: int = 15
    threads: int | None = None
    """torch CPU threads of the controller and sampler figures (default: torch's choice)."""
    engines: tuple[str, ...] = ("eager", "traced", "onnxruntime", "openvino")
    """Engines to time (traced, the reference of the ratios, is always timed)."""
    engine_threads: tuple[int, ...] = (1, 2)
    """Thread counts of the per-call figures (the per-request ones use the first)."""
    batches: tuple[int, ...] = (1, 8)
    """Batch sizes of the per-call figures."""
    rounds: int = 15
    """Interleaved rounds per engine figure (each figure is the median over rounds)."""
    readme: Path | None = None
    """Rewrite the speed section between the engine-timing markers of this README from the result."""
    skip_engines: bool = False
    """Only the controller and sampler figures (the file's former content)."""
    device: str = "cpu"
    """Where the engine figures run: cpu, or cuda (torch on the GPU, and ONNX Runtime's CUDA provider where
    onnxruntime-gpu is installed; OpenVINO is left out there)."""

    def __post_init__(self) -> None:
        from fasa.sampling.options import check_options

        check_options(None, self.device)
        if self.num_steps < 1 or self.repeats < 1:
            raise UsageError(f"--num-steps and --repeats must be >= 1, got {self.num_steps}, {self.repeats}")
        if self.rounds < 1:
            raise UsageError(f"--rounds must be >= 1, got {self.rounds}")
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"--threads must be >= 1, got {self.threads}")
        from fasa.sampling.options import ENGINES

        unknown = [e for e in self.engines if e not in ENGINES or e == "auto"]
        if unknown:
            raise UsageError(f"--engines takes {[e for e in ENGINES if e != 'auto']}, got {unknown}")
        if not self.engine_threads or not self.batches or min(self.engine_threads + self.batches) < 1:
            raise UsageError(f"--engine-threads and --batches must be >= 1, got {self.engine_threads}, {self.batches}")


@dataclass(frozen=True)
class ExportLeRobotArgs:
    """Convert a task's demonstrations (`fasa data`'s) to a local LeRobot dataset (LeRobot 0.4's v3.0 format, no hub).

    Runs in LeRobot's venv: `make lerobot-sim`, then `.venv-lerobot/bin/fasa export-lerobot ...`. Frame t of an episode
    is (state observation t, action t); observation.state is the robot's joint positions and velocities (the first
    --proprio-dims entries of the state), observation.environment_state the rest (object and goal poses), action the
    pd_ee_delta_pos action. OUT/meta/fasa_export.json records what was exported. Train on it with
    `lerobot-train --dataset.repo_id=REPO_ID --dataset.root=OUT ...` (scripts/lerobot_train.sh).
    """

    task: str = "PickCube-v1"
    demos: Path = Path("data/demos")
    """The demonstrations' root (DEMOS/TASK, as `fasa data --root` made it)."""
    out: Path | None = None
    """The dataset's folder; default data/lerobot/TASK."""
    repo_id: str | None = None
    """The dataset's name for LeRobot (only a name: nothing is pushed); default local/TASK."""
    fps: int = 20
    """Frames per second (ManiSkill3's control frequency for these tasks)."""
    proprio_dims: int = 18
    """How many leading state entries are observation.state (ManiSkill3's Panda: 9 joint positions, 9 velocities)."""
    max_episodes: int | None = None
    """Export only the first N demonstrations (default all)."""
    overwrite: bool = False
    """Replace OUT if it exists."""

    def __post_init__(self) -> None:
        if self.fps < 1 or self.proprio_dims < 1 or (self.max_episodes is not None and self.max_episodes < 1):
            raise UsageError(
                f"need --fps >= 1, --proprio-dims >= 1 and --max-episodes >= 1, got {self.fps}, {self.proprio_dims}, "
                f"{self.max_episodes}"
            )

    @property
    def out_dir(self) -> Path:
        return self.out if self.out is not None else Path("data/lerobot") / self.task


def export_lerobot(args: ExportLeRobotArgs) -> None:
    from fasa.adapters.lerobot_dataset import export_demos

    summary = export_demos(
        args.task,
        args.demos,
        args.out_dir,
        repo_id=args.repo_id,
        fps=args.fps,
        proprio_dims=args.proprio_dims,
        max_episodes=args.max_episodes,
        overwrite=args.overwrite,
    )
    print(
        f"{args.task}: {summary['episodes']} episodes, {summary['frames']} frames -> {summary['root']} "
        f"(repo_id {summary['repo_id']}; what was exported: {summary['root']}/meta/fasa_export.json)"
    )


SWEEPS = ("", "-probe")
"""The committed below-the-knee sweeps of a task, sampler and K: results/knee/TASK-SAMPLER-K plus these suffixes
(experiments/knee.toml and experiments/probe.toml)."""


def bench_modes(task: str, sampler: str, base_steps: int) -> tuple[tuple[str, ...], str | None]:
    """baseline and fasa, plus the fastest kept-success static and adaptive schedules across the committed sweeps
    (and where they came from): what `fasa bench` runs where no tuned schedule fits."""
    from fasa.eval.results import load_run
    from fasa.paths import find_result
    from fasa.reporting.knee import fastest_kept, schedule_steps

    best: dict[str, tuple[float, str]] = {}
    sources = []
    for suffix in SWEEPS:
        sweep = find_result(f"knee/{task}-{sampler}-{base_steps}{suffix}")
        if sweep is None:
            continue
        sources.append(str(sweep))
        summary, _ = load_run(sweep)
        for kind, mode in fastest_kept(summary).items():
            if mode is not None and (kind not in best or schedule_steps(summary, mode) < best[kind][0]):
                best[kind] = (schedule_steps(summary, mode), mode)
    modes = ["baseline", "fasa"] + [best[k][1] for k in ("static", "adaptive") if k in best]
    return tuple(dict.fromkeys(modes)), ", ".join(sources) or None


TUNED_SCHEDULE = "tune/{task}-ddim-16/schedule.json"
"""Under results/: the committed `fasa tune` of a task's shipped policy on DDIM K = 16 (experiments/tune.toml),
the schedule `fasa bench` shows."""
SYNTHETIC_STEPS = 16
"""K of `fasa bench --synthetic` (no policy, no schedule to take one from)."""


def tuned_schedule_file(task: str) -> Path:
    """Where the committed tuned schedule of ``task``'s shipped policy is, under ./results or the checkout's (the
    first that holds it; ./results where none does)."""
    from fasa.paths import checkout_root

    relative = TUNED_SCHEDULE.format(task=task)
    roots = [Path("results")] + ([checkout_root() / "results"] if checkout_root() is not None else [])
    return next((root / relative for root in roots if (root / relative).is_file()), roots[0] / relative)


@dataclass(frozen=True)
class BenchPlan:
    """What `fasa bench` runs, decided before anything runs."""

    sampler: str
    base_steps: int
    modes: tuple[str, ...]
    notes: tuple[str, ...]
    """What it prints first: the tuned schedule with its evidence, or the one line saying why none runs."""


def bench_plan(args: BenchArgs, policy: Path, committed: Path | None = None) -> BenchPlan:
    """The sampler, K and modes of `fasa bench` for the shipped ``policy``: the baseline against the tuned
    schedule (``--schedule``, else the ``committed`` one, by default :func:`tuned_schedule_file`) on the sampler
    and K it was tuned on; where the committed one is missing, or tuned on another sampler, K or weights than the
    run's, the knee sweeps' modes (:func:`bench_modes`) with one line saying why. A --schedule given is checked
    by `fasa eval` (a one-line refusal), never replaced."""
    from fasa.modes import SCHEDULE_PREFIX
    from fasa.policies.loading import resolve
    from fasa.tuning.schedule import folder_sha256, read_schedule

    path = args.schedule
    if path is None:
        committed = committed if committed is not None else tuned_schedule_file(args.task)
        path = committed if committed.is_file() else None
    tuned = read_schedule(path) if path is not None else None
    own = None if tuned is None else (tuned.sampler, tuned.base_steps)
    resolved = resolve(policy, "fasa", args.sampler, args.base_steps, tuned=own, command="fasa bench")
    sampler, base_steps = resolved.sampler, resolved.base_steps
    if args.modes:
        return BenchPlan(sampler, base_steps, tuple(args.modes), ())
    why = None
    if tuned is None:
        why = f"no tuned schedule at {committed}"
    elif args.schedule is None and own != (sampler, base_steps):
        why = f"{path} was tuned on {tuned.sampler} K={tuned.base_steps}, not {sampler} K={base_steps}"
    elif args.schedule is None and folder_sha256(policy) != tuned.weights_sha256:
        why = f"{path} was tuned for other weights than {policy}'s"
    if why is None:
        modes = ("baseline", f"{SCHEDULE_PREFIX}{path}")
        return BenchPlan(sampler, base_steps, modes, (describe_schedule(tuned),))
    modes, sweep = bench_modes(args.task, sampler, base_steps)
    kept = ", ".join(modes[2:])
    found = "" if not sweep else f" ({kept or 'none'}: the fastest that kept the baseline's success in {sweep})"
    return BenchPlan(sampler, base_steps, modes, (f"fasa bench: {why}; running {', '.join(modes)} instead{found}",))


def describe_schedule(tuned: Schedule) -> str:
    """The tuned schedule and the evidence `fasa tune` left in its file: the search's table and its choice (the
    mode, its step ratio, the paired success difference with its always-valid bound, the episodes spent)."""
    from fasa.eval.tune import format_schedule

    head = f"the tuned schedule {tuned.path}: {tuned.mode} on {tuned.sampler} K={tuned.base_steps}"
    try:
        return f"{head}, as `fasa tune` chose it\n{format_schedule(tuned.data)}"
    except (KeyError, TypeError, ValueError):  # a schedule written by hand holds no search
        return f"{head} (its file records no search)"


def bench(args: BenchArgs) -> None:
    if args.synthetic:
        synthetic_schedule(args.base_steps or SYNTHETIC_STEPS, args.modes or SYNTHETIC_MODES)
        return
    import time

    from fasa.eval.evaluate import EvalArgs, evaluate
    from fasa.paths import find_policy, where_looked

    policy = find_policy(args.task)
    if policy is None:
        raise UsageError(
            f"no shipped policy for {args.task} (looked in {where_looked(args.task)}); "
            "`fasa bench --synthetic` shows the controller without one"
        )
    plan = bench_plan(args, policy)
    for note in plan.notes:
        print(note + "\n")
    out = args.out or Path("runs/bench") / f"{args.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    evaluate(
        EvalArgs(
            task=args.task,
            modes=plan.modes,
            episodes=args.episodes,
            out=out,
            workers=args.workers,
            policy=policy,
            sampler=plan.sampler,
            base_steps=plan.base_steps,
            engine=args.engine,
            device=args.device,
        )
    )
    print(f"\nper-episode traces and summary.json in {out}")


def synthetic_schedule(base_steps: int, modes: tuple[str, ...] = SYNTHETIC_MODES) -> None:
    from fasa.bench.trace import schedules

    rows = schedules({mode: mode_config(mode, base_steps, None) for mode in modes})
    width = max(len(m) for m in modes) + 2
    print(f"FASA step schedule on a synthetic grasp episode (K = {base_steps})\n")
    header = f"{'req':>3} {'phase':<6} {'alpha':>6} {'motion':>6} " + "".join(f"{m:>{width}}" for m in modes)
    print(header)
    print("-" * len(header))
    for row in rows:
        first = row.decisions[modes[0]]
        print(
            f"{row.request:>3} {row.phase:<6} {first.alpha:>6.2f} {first.motion_index:>6.2f} "
            + "".join(f"{row.decisions[m].steps:>{width}}" for m in modes)
        )
    print("-" * len(header))
    means = {m: sum(r.decisions[m].steps for r in rows) / len(rows) for m in modes}
    print(f"{'mean steps':<25}" + "".join(f"{means[m]:>{width}.1f}" for m in modes))
    print(f"{'step ratio vs K':<25}" + "".join(f"{base_steps / means[m]:>{width}.2f}" for m in modes))


def data(args: DataArgs) -> None:
    from fasa.data.demos import generate_demos, generate_rgb_demos

    for task in args.tasks:
        generate_demos(task, args.num_demos, args.root, args.start_seed)
        if args.obs_mode == "rgb":
            generate_rgb_demos(task, args.root, args.image_size)


def timing(args: TimingArgs) -> None:
    from fasa.bench.timing import controller_decision_us, sampler_overhead
    from fasa.io import write_json_atomic
    from fasa.provenance import cpu_model, machine

    result = {
        "machine": f"{machine()}, {cpu_model()}",
        "command": "fasa timing " + " ".join(sys.argv[2:]),
        "controller": controller_decision_us(),
        "sampler": sampler_overhead(args.num_steps, args.repeats, args.threads),
    }
    if not args.skip_engines:
        from fasa.bench.timing import engine_timing, format_engines, write_readme_block

        engines = tuple(e for e in args.engines if args.device == "cpu" or e != "openvino")
        result["engines"] = engine_timing(engines, args.engine_threads, args.batches, args.rounds, args.device)
        print(format_engines(result["engines"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)
    if args.readme is not None and "engines" in result:
        write_readme_block(args.readme, result, args.out)
    print(json.dumps({k: v for k, v in result.items() if k != "engines"}, indent=2))


def _commands() -> dict:
    from fasa.bench.costs import TimingCostsArgs, timing_costs
    from fasa.eval.calibrate import CalibrateArgs, calibrate
    from fasa.eval.evaluate import EvalArgs, evaluate
    from fasa.eval.sweep import SweepArgs, sweep
    from fasa.eval.tune import TuneArgs, tune
    from fasa.reporting.args import ReportArgs
    from fasa.reporting.build import report
    from fasa.serve.commands import LoadtestArgs, ServeArgs, loadtest, serve
    from fasa.ship import ShipArgs, ship
    from fasa.train import TrainArgs

    def train(args):
        from fasa.train import main as run_training

        return run_training(args)

    return {
        "bench": (bench, BenchArgs),
        "calibrate": (calibrate, CalibrateArgs),
        "data": (data, DataArgs),
        "eval": (evaluate, EvalArgs),
        "export-lerobot": (export_lerobot, ExportLeRobotArgs),
        "train": (train, TrainArgs),
        "report": (report, ReportArgs),
        "serve": (serve, ServeArgs),
        "loadtest": (loadtest, LoadtestArgs),
        "ship": (ship, ShipArgs),
        "sweep": (sweep, SweepArgs),
        "timing": (timing, TimingArgs),
        "timing-costs": (timing_costs, TimingCostsArgs),
        "tune": (tune, TuneArgs),
    }


def check_subcommand(argv: list[str], names: list[str]) -> None:
    """The first argument that is not an option must name a subcommand, whatever follows it: tyro would print
    the top-level help and exit 0 for `fasa nosuch --help`, and a boxed message for `fasa nosuch`."""
    given = next((a for a in argv if not a.startswith("-")), None)
    if given is None:
        if not any(a in ("-h", "--help") for a in argv):
            raise UsageError(f"a subcommand is needed: one of {', '.join(names)} (fasa --help lists them)")
    elif given not in names:
        raise UsageError(f"unknown subcommand {given!r}; the subcommands are {', '.join(names)}")


def main(argv: list[str] | None = None) -> None:
    commands = _commands()
    try:
        check_subcommand(sys.argv[1:] if argv is None else list(argv), list(commands))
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


if __name__ == "__main__":
    main()
