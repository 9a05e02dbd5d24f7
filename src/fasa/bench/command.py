"""`fasa bench`: the shipped policy under its tuned schedule against the fixed-K baseline (or, where none fits,
the committed sweeps' fastest kept-success schedules), or with --synthetic the controller's step schedule over
a synthetic grasp episode. Its plan is decided before anything runs; heavy imports happen when it runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fasa.errors import UsageError
from fasa.modes import check_modes, mode_config, parse_mode

if TYPE_CHECKING:
    from fasa.schedule_file import Schedule


SYNTHETIC_MODES = ("fasa", "range-only", "step-only", "baseline")


@dataclass(frozen=True)
class BenchArgs:
    """The main job: the shipped PickCube policy in ManiSkill3 under the schedule `fasa tune` chose and confirmed
    for it (the committed results/tune/TASK-ddim-16/schedule.json, DDIM with K = 16), against the fixed-K baseline on
    the same paired episodes, on the fastest engine this machine has, after the evidence the search left in that
    file (the schedule, its step ratio, its paired success difference with the always-valid lower bound, its
    confirmation on fresh seeds); then the compound speedup over the baseline on traced torch.

    Where no tuned schedule fits (none for the task, another --sampler or --base-steps than it was tuned on, other
    weights, or never confirmed), one line says so and it runs the baseline, FASA and the fastest schedules that
    kept the baseline's success in the committed below-the-knee sweeps (results/knee/TASK-SAMPLER-K) instead.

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
    """What computes the denoiser calls: eager, traced, onnxruntime, openvino or auto, the fastest this machine has
    for the policy (the default, as `fasa eval`)."""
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
    from fasa.schedule_file import folder_sha256, read_schedule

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
    elif args.schedule is None and not tuned.confirmed:
        why = f"{path} was not confirmed on fresh seeds (rerun its `fasa tune` command to confirm it)"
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
    summary = evaluate(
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
    print("\n" + compound_speedup(summary, policy, plan, args.device))
    print(f"\nper-episode traces and summary.json in {out}")


def compound_speedup(summary: dict, policy: Path, plan: BenchPlan, device: str = "cpu") -> str:
    """What the user gets against what they run today: each mode's request latency ratio to the baseline on the run's
    engine (paired, interleaved episodes), times the engine's per-call ratio to traced torch (``auto``'s interleaved
    measurement on this machine): the compound speedup over the baseline's budget on torch."""
    from fasa.eval.default_engine import engine_ratio
    from fasa.results_io import recorded_engine

    engine = recorded_engine(summary) or "traced"
    ratio = engine_ratio(policy, plan.sampler, plan.base_steps, device) if engine != "traced" else 1.0
    base = summary["modes"]["baseline"]["latency_ms"]["mean"]
    rows = [f"compound speedup against the baseline ({plan.sampler} K={plan.base_steps}) on traced torch:"]
    for mode, entry in summary["modes"].items():
        latency = base / entry["latency_ms"]["mean"]
        rows.append(
            f"  {mode}: {latency:.2f}x latency on {engine} x {ratio:.2f}x {engine} over traced per call "
            f"= {latency * ratio:.2f}x; success {100 * entry['success_rate']:.0f} %"
        )
    return "\n".join(rows)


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


__all__ = [
    "SWEEPS",
    "SYNTHETIC_MODES",
    "SYNTHETIC_STEPS",
    "TUNED_SCHEDULE",
    "BenchArgs",
    "BenchPlan",
    "bench",
    "bench_modes",
    "bench_plan",
    "compound_speedup",
    "describe_schedule",
    "synthetic_schedule",
    "tuned_schedule_file",
]
