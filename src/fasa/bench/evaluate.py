"""`fasa eval`: FASA against the fixed-step baseline, its ablations and static schedules.

Paired design: episode i runs on env seed ``seed + i`` in every mode, with the same sampler
noise per (episode, request), and modes are interleaved episode by episode so that drift of
a shared machine hits them alike. ``static-match:MODE`` runs once MODE is done, at MODE's
measured mean steps. Every finished episode is appended to ``episodes.jsonl`` at once; a
killed run started again resumes from it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fasa.bench.rollout import ROLLOUT_VERSION
from fasa.bench.stats import paired_difference, wilson_interval
from fasa.config import FASAConfig
from fasa.errors import UsageError
from fasa.io import append_json_line, drop_torn_tail, read_json_lines, write_json_atomic
from fasa.provenance import provenance

DIRECT_MODES = ("baseline", "fasa", "fasa-plus", "fasa-force-free", "range-only", "step-only")
SAMPLERS = ("ddpm", "ddim", "dpm")
EPISODES_FILE = "episodes.jsonl"
SUMMARY_FILE = "summary.json"
RUN_FILE = "run.json"


def default_policy_path(task: str) -> Path:
    return Path(__file__).resolve().parents[3] / "checkpoints" / task


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate FASA modes on a ManiSkill3 task with a trained Diffusion Policy."""

    task: str = "PickCube-v1"
    """ManiSkill3 env id."""
    modes: tuple[str, ...] = ("baseline", "fasa")
    """baseline, fasa, fasa-plus, fasa-force-free, range-only, step-only, static-N, static-match[:MODE]."""
    episodes: int = 100
    seed: int = 1000
    """Episode i uses env seed SEED + i (training demonstrations use seeds below 1000)."""
    out: Path | None = None
    """Result folder; default runs/eval/TASK-SAMPLER-K."""
    sampler: str = "ddpm"
    """ddpm, ddim or dpm (DPM-Solver++)."""
    base_steps: int | None = None
    """K of the baseline; default the policy's own (100) for ddpm, 16 for ddim and dpm."""
    policy: Path | None = None
    """Policy checkpoint folder; default checkpoints/TASK."""
    workers: int = 1
    """Episodes run at once, one process each (2 fit this 2-core CPU)."""
    threads: int = 1
    """torch threads per worker."""
    trace: bool | None = None
    """Sample through a traced, frozen U-Net (same actions, ~1.5x faster on this CPU), or
    eagerly (False). Default: traced for a new run; a resumed run keeps what its run.json
    records, so the latencies inside one run are never mixed."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"--sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.workers < 1 or self.threads < 1:
            raise ValueError(f"--workers and --threads must be >= 1, got {self.workers}, {self.threads}")
        if not self.modes:
            raise ValueError("--modes needs at least one mode")
        if len(set(self.modes)) != len(self.modes):
            raise ValueError(f"--modes lists a mode twice: {self.modes}")
        for mode in self.modes:
            parse_mode(mode)
            if mode.startswith("static-match"):
                target = static_match_target(mode)
                if target not in self.modes:
                    raise ValueError(f"{mode} needs {target} among --modes")

    @property
    def k(self) -> int:
        return self.base_steps if self.base_steps is not None else (100 if self.sampler == "ddpm" else 16)

    @property
    def out_dir(self) -> Path:
        return Path(self.out) if self.out is not None else Path("runs/eval") / f"{self.task}-{self.sampler}-{self.k}"

    @property
    def policy_dir(self) -> Path:
        return Path(self.policy) if self.policy is not None else default_policy_path(self.task)


def static_match_target(mode: str) -> str:
    return mode.split(":", 1)[1] if ":" in mode else "fasa"


def parse_mode(mode: str) -> str:
    """Validate a mode name; returns its kind: direct, static or static-match."""
    if mode in DIRECT_MODES:
        return "direct"
    if mode.startswith("static-match"):
        if mode != "static-match" and not mode.startswith("static-match:"):
            raise ValueError(f"bad mode {mode!r}: write static-match or static-match:MODE")
        target = static_match_target(mode)
        if target not in DIRECT_MODES or target == "baseline":
            raise ValueError(f"{mode}: MODE must be one of {DIRECT_MODES[1:]}")
        return "static-match"
    if mode.startswith("static-"):
        steps = mode.removeprefix("static-")
        if not steps.isdigit() or int(steps) < 1:
            raise ValueError(f"bad mode {mode!r}: static-N needs an integer N >= 1")
        return "static"
    raise ValueError(f"unknown mode {mode!r}; choose from {DIRECT_MODES}, static-N, static-match[:MODE]")


def mode_config(mode: str, k: int, fasa_stats: dict | None, static_steps: int | None = None) -> FASAConfig:
    """The controller configuration of a mode (static modes run a baseline at N steps)."""
    if mode == "baseline":
        return FASAConfig(base_steps=k, mode="baseline")
    if mode == "fasa":
        return FASAConfig(base_steps=k)
    if mode == "fasa-force-free":
        return FASAConfig(base_steps=k, w_force=0.0)
    if mode == "range-only":
        return FASAConfig(base_steps=k, mode="range_only")
    if mode == "step-only":
        return FASAConfig(base_steps=k, mode="step_only")
    if mode == "fasa-plus":
        if not fasa_stats:
            raise ValueError("fasa-plus needs the policy's fasa_stats (MotionIndex median/std of its demonstrations)")
        return FASAConfig(
            base_steps=k,
            contact_threshold=0.5,
            motion_center=fasa_stats["motion_median"],
            motion_scale=max(fasa_stats["motion_std"], 1e-3),
        )
    steps = static_steps if static_steps is not None else int(mode.removeprefix("static-"))
    return FASAConfig(base_steps=steps, mode="baseline", min_steps=1, max_steps=max(steps, 1))


# -- workers -------------------------------------------------------------------------------
_WORKER: dict = {}


def _init_worker(args_dict: dict) -> None:
    import torch

    from fasa.envs.maniskill import make_env
    from fasa.policies.diffusion_policy import DiffusionPolicy

    torch.set_num_threads(args_dict["threads"])
    policy = DiffusionPolicy.load(args_dict["policy"])
    policy.use_sampler(args_dict["sampler"], args_dict["k"])
    if args_dict["trace"]:
        policy.trace_for_inference()
    c = policy.config
    env = make_env(args_dict["task"], obs_mode="rgb" if c.uses_images else "state", image_size=c.image_size)
    _WORKER.update(policy=policy, env=env)


def _run_job(job: dict) -> dict:
    from fasa.bench.rollout import run_episode
    from fasa.runtime import FASARuntime

    policy = _WORKER["policy"]
    config = FASAConfig.from_dict(job["config"])
    runtime = FASARuntime(policy, config)
    record = run_episode(runtime, _WORKER["env"], job["seed"], use_force=config.w_force > 0)
    line = {"mode": job["mode"], "episode": job["episode"], **asdict(record)}
    line["static_steps"] = job.get("static_steps")
    line["traced"] = _WORKER["policy"].traced
    return line


def _round_floats(values: list, digits: int = 4) -> list:
    return [None if v is None or (isinstance(v, float) and math.isnan(v)) else round(v, digits) for v in values]


def _median_or_none(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


# -- summary -------------------------------------------------------------------------------
def summarize(lines: list[dict], run: dict) -> dict:
    by_mode: dict[str, list[dict]] = {}
    for line in lines:
        by_mode.setdefault(line["mode"], []).append(line)
    for episodes in by_mode.values():
        episodes.sort(key=lambda e: e["episode"])
    base = by_mode.get("baseline")
    base_latency = float(np.mean([x for e in base for x in e["latency_ms"]])) if base else None
    base_steps = float(np.mean([x for e in base for x in e["steps"]])) if base else None
    modes = {}
    for mode in run["modes"]:
        episodes = by_mode.get(mode, [])
        if not episodes:
            continue
        latency = np.array([x for e in episodes for x in e["latency_ms"]])
        steps = np.array([x for e in episodes for x in e["steps"]])
        successes = sum(e["success"] for e in episodes)
        entry = {
            "success_rate": successes / len(episodes),
            "success_ci95": list(wilson_interval(successes, len(episodes))),
            "episodes": len(episodes),
            "mean_steps": float(steps.mean()),
            "median_steps": float(np.median(steps)),
            "latency_ms": {
                "mean": float(latency.mean()),
                "median": float(np.median(latency)),
                "p95": float(np.percentile(latency, 95)),
            },
            "controller_us": float(np.median([x for e in episodes for x in e["controller_us"]])),
            # lines from before encode_ms was recorded have none
            "encode_ms": _median_or_none([x for e in episodes for x in e.get("encode_ms", [])]),
            "speedup": base_latency / float(latency.mean()) if base_latency else None,
            "step_ratio": base_steps / float(steps.mean()) if base_steps else None,
            "requests": int(len(steps)),
        }
        if episodes[0].get("static_steps") is not None:
            entry["static_steps"] = episodes[0]["static_steps"]
        if base and mode != "baseline":
            paired = {e["episode"]: e["success"] for e in base}
            common = [e for e in episodes if e["episode"] in paired]
            entry["success_diff_vs_baseline"] = paired_difference(
                [e["success"] for e in common], [paired[e["episode"]] for e in common]
            )
        modes[mode] = entry
    return {
        "task": run["task"],
        "policy": run["policy"],
        "sampler": run["sampler"],
        "base_steps": run["base_steps"],
        "episodes": run["episodes"],
        "seed": run["seed"],
        "machine": run.get("machine"),
        "modes": modes,
    }


def evaluate(args: EvalArgs) -> dict:
    """Run (or resume) an evaluation and write episodes.jsonl and summary.json; returns the summary."""
    from tqdm import tqdm

    from fasa.envs.maniskill import task_spec
    from fasa.policies.checkpoint import read_json

    task_spec(args.task)
    meta = read_json(args.policy_dir / "config.json")
    out = args.out_dir
    run = {
        "task": args.task,
        "policy": str(args.policy_dir),
        "sampler": args.sampler,
        "base_steps": args.k,
        "episodes": args.episodes,
        "seed": args.seed,
        "modes": list(args.modes),
    }
    out.mkdir(parents=True, exist_ok=True)
    run_path = out / RUN_FILE
    if run_path.exists():
        previous = json.loads(run_path.read_text())
        same = {k: previous.get(k) for k in run} == run
        if not same:
            raise FileExistsError(f"{out} holds a different evaluation ({previous}); choose another --out")
        if (out / SUMMARY_FILE).exists():
            print(f"{out} is already finished; its summary is {out / SUMMARY_FILE}")
            return json.loads((out / SUMMARY_FILE).read_text())
        rollout = previous.get("rollout", 1)  # runs from before the field used the history-dependent rollout
        if rollout != ROLLOUT_VERSION:
            raise UsageError(
                f"{out} was made with rollout {rollout}, this fasa rolls out episodes with version "
                f"{ROLLOUT_VERSION}; resuming would mix the two (start a new --out)"
            )
        unet = previous.get("unet", "eager")  # runs from before the option ran eagerly
        if args.trace is not None and args.trace != (unet == "traced"):
            raise ValueError(
                f"{out} was measured with the U-Net {unet}; resuming it "
                f"{'traced' if args.trace else 'eager'} would mix latencies (leave --trace out to resume)"
            )
    else:
        unet = "eager" if args.trace is False else "traced"
        write_json_atomic(run_path, {**run, "unet": unet, "rollout": ROLLOUT_VERSION, **provenance()})
    run["machine"] = json.loads(run_path.read_text()).get("machine")

    episodes_path = out / EPISODES_FILE
    lines, torn = read_json_lines(episodes_path)
    if torn:
        drop_torn_tail(episodes_path, lines)
    done = {(line["mode"], line["episode"]) for line in lines}
    stats = meta.get("fasa_stats")

    worker_args = {
        "policy": str(args.policy_dir),
        "sampler": args.sampler,
        "k": args.k,
        "task": args.task,
        "threads": args.threads,
        "trace": unet == "traced",
    }
    direct = [m for m in args.modes if parse_mode(m) != "static-match"]
    matched = [m for m in args.modes if parse_mode(m) == "static-match"]
    total = args.episodes * len(args.modes)
    bar = tqdm(total=total, initial=len(done), desc=f"eval {args.task}", unit="ep")

    def phase_jobs(modes: list[str], static_steps: dict[str, int]) -> list[dict]:
        jobs = []
        for i in range(args.episodes):
            for mode in modes:
                if (mode, i) in done:
                    continue
                steps = static_steps.get(mode)
                config = mode_config(mode, args.k, stats, steps)
                jobs.append(
                    {
                        "mode": mode,
                        "episode": i,
                        "seed": args.seed + i,
                        "config": config.to_dict(),
                        "static_steps": steps,
                    }
                )
        return jobs

    def run_jobs(jobs: list[dict], pool) -> None:
        results = pool.imap(_run_job, jobs) if pool is not None else map(_run_job, jobs)
        with episodes_path.open("a") as file:
            for line in results:
                for key in (
                    "latency_ms",
                    "controller_us",
                    "encode_ms",
                    "s_min",
                    "s_max",
                    "motion_index",
                    "delta_vision",
                    "delta_force",
                    "force_norm",
                ):
                    line[key] = _round_floats(line[key])
                append_json_line(file, line)
                lines.append(line)
                bar.update(1)
                rates = {}
                for mode in args.modes:
                    finished = [x["success"] for x in lines if x["mode"] == mode]
                    if finished:
                        rates[mode] = f"{100 * sum(finished) / len(finished):.0f}%"
                bar.set_postfix(rates)

    started = time.time()
    pool = None
    if args.workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(args.workers, initializer=_init_worker, initargs=(worker_args,))
    else:
        _init_worker(worker_args)
    try:
        run_jobs(phase_jobs(direct, {}), pool)
        if matched:
            static_steps = {}
            for mode in matched:
                target = [x for line in lines if line["mode"] == static_match_target(mode) for x in line["steps"]]
                static_steps[mode] = max(1, int(round(float(np.mean(target)))))
            run_jobs(phase_jobs(matched, static_steps), pool)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        bar.close()

    summary = summarize(lines, run)
    summary["wall_time_s"] = round(time.time() - started, 1)
    summary["workers"] = args.workers  # wall time depends on it; kept out of run.json so resuming with more works
    image_size = meta.get("config", {}).get("image_size")
    summary["observation"] = f"rgb{image_size}" if image_size else "state"
    # latencies depend on it; lines written before the option existed ran eagerly
    traced = {bool(line.get("traced", False)) for line in lines}
    summary["unet"] = "traced" if traced == {True} else "eager" if traced == {False} else "mixed (traced and eager)"
    summary["rollout"] = json.loads(run_path.read_text()).get("rollout", 1)
    write_json_atomic(out / SUMMARY_FILE, summary)
    print_summary(summary)
    return summary


def print_summary(summary: dict) -> None:
    print(
        f"\n{summary['task']}  sampler={summary['sampler']}  K={summary['base_steps']}  "
        f"episodes={summary['episodes']}  seed={summary['seed']}"
    )
    print(f"{'mode':<26}{'success':>9}{'95% CI':>16}{'steps':>8}{'latency ms':>12}{'speedup':>9}{'step ratio':>11}")
    for mode, m in summary["modes"].items():
        ci = f"[{100 * m['success_ci95'][0]:.0f}, {100 * m['success_ci95'][1]:.0f}]"
        speedup = f"{m['speedup']:.2f}x" if m["speedup"] else "-"
        ratio = f"{m['step_ratio']:.2f}x" if m["step_ratio"] else "-"
        label = mode + (f" (N={m['static_steps']})" if "static_steps" in m else "")
        print(
            f"{label:<26}{100 * m['success_rate']:>8.1f}%{ci:>16}{m['mean_steps']:>8.1f}"
            f"{m['latency_ms']['mean']:>12.1f}{speedup:>9}{ratio:>11}"
        )
