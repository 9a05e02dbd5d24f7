"""`fasa tune`: the fastest schedule that keeps the fixed-K baseline's success, found in the simulator.

Candidates are every static N in 1..K-1 and adaptive modes (by default fasa-plus with a step
floor and the denoiser-consistency probe; any `fasa eval` mode name may be added). "Kept" is
`fasa eval`'s paired comparison against the baseline (same env seeds, same sampler noise): the
paired success difference's lower 95 % bound is at least ``-margin`` points. The search is
:mod:`fasa.tuning.sequential` (anytime-valid bisection: betting confidence sequences with a
weighted Bonferroni split over the candidates, so the chance of answering with a schedule that
truly loses more than the margin stays under 5 % however many looks the search takes).

Episodes run through `fasa eval`'s machinery: the same jobs, workers and Ray backends, every
finished episode appended to ``episodes.jsonl`` at once, the folder's writer lock, and a killed
run resumes by replaying its episodes through the search. The result folder holds
``schedule.json`` (read by `fasa eval --schedule`, `fasa serve --schedule`,
``FASARuntime.from_schedule`` and the LeRobot adapter), ``summary.json`` (`fasa eval`'s
summary of every mode run, with the search) and ``tune.png`` (success against mean calls,
the chosen point marked).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError
from fasa.tuning.sequential import ALPHA, MU_TOP

PROCEDURE = (
    "anytime-valid bisection: per candidate a betting confidence sequence for the paired success difference "
    "(Waudby-Smith and Ramdas 2024; a nonnegative supermartingale, so Ville's inequality bounds the chance of "
    "ever keeping a candidate that loses more than the margin by its share of alpha, at any number of looks), "
    "alpha = 5 % split over the candidate set before any episode (weighted Bonferroni: static N by 2^-depth in "
    "the bisection tree, adaptive ones as the root), so P(answer loses more than the margin) <= 5 % whatever "
    "the search looks at and whether or not success is monotone in N; bisection over N (monotonicity used only "
    "to choose what to test next, checked on the data afterwards)"
)
TUNE_KEYS = ("command", "candidates", "margin", "alpha", "block", "max_pairs", "max_episodes")
"""run.json fields beside `fasa eval`'s that a resumed tune run must repeat."""
SCHEDULE_PLOT = "tune.png"


def default_adaptive(base_steps: int, sampler: str, stats: dict | None, policy_format: str) -> tuple[str, ...]:
    """fasa-plus with a floor of ceil(K/4) steps and the probe (``fasa-plus-probe[min=F]``): where the policy
    has the MotionIndex statistics fasa-plus needs, and a floor of 3 at least (a 2-step DDIM run ends at t = 0)."""
    if not stats or policy_format != "fasa" or base_steps < 4:
        return ()
    floor = max(3, math.ceil(base_steps / 4))
    return (f"fasa-plus-probe[min={floor}]",) if floor < base_steps else ()


@dataclass(frozen=True)
class TuneArgs:
    """Find the fastest schedule that keeps the fixed-K baseline's success (paired episodes in the simulator),
    and write it to schedule.json.

    Procedure: anytime-valid bisection. Each candidate's paired success difference to the baseline gets a
    betting confidence sequence (Waudby-Smith and Ramdas 2024), valid at every look; alpha = 5 % is split over
    the candidates before any episode runs (weighted Bonferroni), so the chance that the answer truly loses
    more than --margin points is at most 5 %, however many looks the search takes and whether or not success
    is monotone in N. Bisection over N chooses what to test next; the monotonicity it assumes is checked on
    the episodes and reported.
    """

    task: str = "PickCube-v1"
    """ManiSkill3 env id or Meta-World MT10 task (as `fasa eval --task`)."""
    policy: Path | None = None
    """Policy checkpoint folder; default the shipped checkpoints/TASK."""
    sampler: str | None = None
    """As `fasa eval --sampler`; default the policy's own."""
    base_steps: int | None = None
    """K of the baseline; as `fasa eval --base-steps`."""
    candidates: tuple[str, ...] | None = None
    """Candidate modes: static-N (1 <= N < K), `statics` (every one of them), or any adaptive `fasa eval` mode
    name (fasa-plus[min=4], probe[min=3,tau=0.004], ...). Default: statics and fasa-plus-probe[min=ceil(K/4)]
    (where the policy has fasa_stats)."""
    margin: float = 5.0
    """Points of success a kept schedule may lose at most: kept = the paired difference's lower 95 % bound
    (always-valid, alpha split over the candidates) >= -MARGIN."""
    max_episodes: int = 3000
    """All episodes of the search (baseline included); at it the search stops and answers with what is kept."""
    max_pairs: int = 400
    """Paired episodes after which a candidate not yet kept counts as not kept."""
    block: int = 10
    """Paired episodes between two decisions (the test is valid at every look; a block of at least the
    number of workers keeps them busy)."""
    seed: int = 5000
    """Pair i runs on env seed SEED + i in every mode. The default keeps the search's episodes apart from
    `fasa eval`'s (from 1000): the chosen schedule was selected on these seeds, so its success here is biased
    upward, and `fasa eval --schedule` on eval's seeds checks it on episodes the search never saw."""
    workers: int = 1
    """Episodes at once (as `fasa eval --workers`)."""
    backend: str = "process"
    """process or ray (as `fasa eval --backend`)."""
    address: str | None = None
    """--backend ray: the cluster (as `fasa eval --address`)."""
    threads: int = 1
    """torch threads per worker."""
    trace: bool | None = None
    """Traced (default) or eager denoiser (as `fasa eval --trace`)."""
    engine: str | None = None
    """What computes the denoiser calls (as `fasa eval --engine`: eager, traced, onnxruntime, openvino, auto);
    a resumed run keeps the engine it recorded."""
    device: str = "cpu"
    """Where torch samples (as `fasa eval --device`): cpu or cuda."""
    max_episode_steps: int | None = None
    """Cap on an episode's env steps; default the task's horizon."""
    out: Path | None = None
    """Result folder; default runs/tune/TASK-SAMPLER-K."""

    def __post_init__(self) -> None:
        if not 0 < self.margin < 100 * MU_TOP:
            raise UsageError(f"--margin must be in (0, {100 * MU_TOP:g}) points, got {self.margin}")
        if self.max_pairs < 1 or self.block < 1 or self.max_episodes < 2:
            raise UsageError(
                f"--max-pairs and --block must be >= 1, --max-episodes >= 2, got {self.max_pairs}, {self.block}, "
                f"{self.max_episodes}"
            )
        probe = self._eval_args(("baseline",))  # resolves sampler and K (and checks the task, workers, ...)
        object.__setattr__(self, "sampler", probe.sampler)
        object.__setattr__(self, "base_steps", probe.base_steps)
        object.__setattr__(self, "candidates", self._resolve_candidates(probe))

    def _eval_args(self, modes: tuple[str, ...]):
        from fasa.eval.evaluate import EvalArgs

        return EvalArgs(
            task=self.task,
            modes=modes,
            episodes=self.max_pairs,
            seed=self.seed,
            out=self.out_dir if self.base_steps is not None else None,
            sampler=self.sampler,
            base_steps=self.base_steps,
            policy=self.policy,
            workers=self.workers,
            backend=self.backend,
            address=self.address,
            max_episode_steps=self.max_episode_steps,
            threads=self.threads,
            trace=self.trace,
            engine=self.engine,
            device=self.device,
        )

    def _resolve_candidates(self, probe) -> tuple[str, ...]:
        from fasa.modes import is_adaptive, parse_mode

        k = probe.base_steps
        names = self.candidates
        if names is None:
            names = ("statics", *default_adaptive(k, probe.sampler, _stats(probe.policy_dir), probe.policy_format))
        resolved: list[str] = []
        for name in names:
            if name == "statics":
                resolved += [f"static-{n}" for n in range(1, k)]
                continue
            mode = parse_mode(name)
            if mode.kind == "static" and not 1 <= mode.steps < k:
                raise UsageError(f"--candidates {name}: a static candidate needs 1 <= N < K={k}")
            if mode.kind != "static" and not is_adaptive(name):
                raise UsageError(
                    f"--candidates {name}: a candidate is static-N or an adaptive mode (the baseline is always run)"
                )
            resolved.append(name)
        resolved = list(dict.fromkeys(resolved))
        if not resolved:
            raise UsageError("--candidates: no candidate to tune")
        return tuple(resolved)

    @property
    def out_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        return Path("runs/tune") / f"{self.task}-{self.sampler}-{self.base_steps}"

    def eval_args(self):
        """The `fasa eval` arguments of the same run (every candidate and the baseline as its modes)."""
        return self._eval_args(("baseline", *self.candidates))

    def command(self) -> str:
        """The command line that regenerates this run."""
        defaults = TuneArgs.__dataclass_fields__
        parts = [f"fasa tune --task {self.task}", f"--policy {self.eval_args().policy_dir}"]
        parts.append(f"--sampler {self.sampler} --base-steps {self.base_steps}")
        if self.candidates != TuneArgs(**{**self._fields(), "candidates": None}).candidates:
            parts.append("--candidates " + " ".join(f"'{c}'" if "[" in c else c for c in self.candidates))
        options = ("margin", "max_episodes", "max_pairs", "block", "seed", "workers", "max_episode_steps", "engine")
        for name in (*options, "device"):
            value = getattr(self, name)
            if value != defaults[name].default:
                parts.append(
                    f"--{name.replace('_', '-')} {value:g}"
                    if isinstance(value, float)
                    else f"--{name.replace('_', '-')} {value}"
                )
        parts.append(f"--out {self.out_dir}")
        return " ".join(parts)

    def _fields(self) -> dict:
        return {name: getattr(self, name) for name in TuneArgs.__dataclass_fields__}


def _stats(folder: Path) -> dict | None:
    from fasa.io import read_json_object

    try:
        return read_json_object(Path(folder) / "config.json").get("fasa_stats")
    except Exception:
        return None  # the run reports the folder when it loads it


def _plan(args: TuneArgs):
    from fasa.modes import parse_mode
    from fasa.tuning.sequential import Plan

    statics = tuple(sorted(parse_mode(c).steps for c in args.candidates if parse_mode(c).kind == "static"))
    adaptive = tuple(c for c in args.candidates if parse_mode(c).kind != "static")
    return Plan(
        base_steps=args.base_steps,
        statics=statics,
        adaptive=adaptive,
        margin=args.margin / 100,
        alpha=ALPHA,
        block=args.block,
        max_pairs=args.max_pairs,
        max_episodes=args.max_episodes,
    )


def tune(args: TuneArgs) -> dict:
    """Run (or resume) the search; writes schedule.json, summary.json and tune.png, returns the schedule."""
    from fasa.eval.evaluate import _load_policy_meta
    from fasa.eval.results import open_run
    from fasa.io import weights_digest
    from fasa.modes import runnable_configs

    ev = args.eval_args()
    meta, timesteps = _load_policy_meta(ev)
    runnable_configs(ev.modes, ev.base_steps, meta.get("fasa_stats"), timesteps)  # before a run folder exists
    request = {
        **ev.request(),
        "command": "tune",
        "candidates": list(args.candidates),
        "margin": args.margin,
        "alpha": ALPHA,
        "block": args.block,
        "max_pairs": args.max_pairs,
        "max_episodes": args.max_episodes,
    }
    choice = getattr(ev, "engine_choice", ev.trace)
    folder = open_run(args.out_dir, request, choice, weights_digest(ev.policy_dir))
    try:
        changed = [key for key in TUNE_KEYS if folder.run.get(key) != request[key]]
        if changed:
            details = ", ".join(f"{key} {folder.run.get(key)!r} there, {request[key]!r} now" for key in changed)
            raise UsageError(f"{folder.path} holds a different tune run ({details}); choose another --out")
        return _tune_in(folder, args, ev, meta)
    finally:
        folder.release()


def _known(lines: list[dict]) -> dict[tuple[str, int], tuple[bool, float, int]]:
    return {(x["mode"], x["episode"]): (bool(x["success"]), float(sum(x["steps"])), len(x["steps"])) for x in lines}


def _tune_in(folder, args: TuneArgs, ev, meta: dict) -> dict:
    import contextlib
    import json
    import time

    from tqdm import tqdm

    from fasa.eval.backends import make_backend
    from fasa.eval.runner import worker_setup
    from fasa.io import append_json_line
    from fasa.modes import mode_config, parse_mode
    from fasa.tuning.schedule import SCHEDULE_FILE
    from fasa.tuning.sequential import Search, resume

    if folder.finished:
        print(f"{folder.path} is already finished; its schedule is {folder.path / SCHEDULE_FILE}")
        return json.loads((folder.path / SCHEDULE_FILE).read_text())
    stats = meta.get("fasa_stats")
    configs = {mode: mode_config(mode, args.base_steps, stats) for mode in ev.modes}
    lines = folder.lines
    known = _known(lines)
    ran_before = len(lines)
    search = Search(_plan(args))
    setup = worker_setup(ev, folder.run)

    def job(mode: str, episode: int) -> dict:
        return {
            "mode": mode,
            "episode": episode,
            "seed": args.seed + episode,
            "config": configs[mode].to_dict(),
            "static_steps": parse_mode(mode).steps,
        }

    bar = tqdm(total=args.max_episodes, initial=len(known), desc=f"tune {args.task}", unit="ep")
    started = time.time()
    try:
        with contextlib.ExitStack() as stack:
            pool = None
            while (step := resume(search, known)) is not None:
                missing = [j for j in step.jobs() if j not in known]
                if pool is None:
                    pool = stack.enter_context(make_backend(args.backend, setup, args.workers, args.address))
                lo, hi = step.bracket
                bar.set_description(f"tune {args.task} N in ({lo}, {hi}] testing {step.candidate}")
                with folder.episodes_path.open("a") as file:
                    for line in pool.run([job(m, i) for m, i in missing]):
                        append_json_line(file, line)
                        lines.append(line)
                        known.update(_known([line]))
                        bar.update(1)
                        bar.set_postfix(episodes=len(known), pairs=f"{step.candidate}:{step.stop}")
    finally:
        bar.close()
    schedule, summary = results(folder, args, search, lines, configs)
    summary["wall_time_s"] = round(time.time() - started, 1)
    summary["episodes_run_in_wall_time"] = len(lines) - ran_before  # a resumed run's wall time covers these only
    summary["workers"] = args.workers
    summary["backend"] = args.backend
    _write(folder, schedule, summary)
    print("\n" + format_schedule(schedule))
    return schedule


def results(folder, args: TuneArgs, search, lines: list[dict], configs: dict) -> tuple[dict, dict]:
    """schedule.json's and summary.json's contents from a finished search (pure: the tests rebuild them)."""
    from fasa.eval.summary import summarize
    from fasa.tuning.schedule import FORMAT_VERSION, SCHEDULE_FILE, folder_sha256
    from fasa.tuning.sequential import monotonicity

    ran = [m for m in ("baseline", *args.candidates) if any(x["mode"] == m for x in lines)]
    summary = summarize(lines, {**folder.run, "modes": ran})
    answer = search.answer()
    by_mode = summary["modes"]
    candidates = {}
    for name, c in search.candidates.items():
        if c.status is None:
            continue
        b = search.evidence(name)
        candidates[name] = {
            "status": c.note or c.status,
            "kept": c.status == "kept",
            "pairs": len(c.d),
            "alpha": c.alpha,
            "mean_calls": c.calls,
            "paired_difference": b.mean,
            "lower_bound": b.lower,
            "upper_bound": b.upper,
            "success_rate": by_mode[name]["success_rate"],
        }
    base_eps = by_mode["baseline"]["episodes"] if "baseline" in by_mode else 0
    latency_pairs, latency_note = 0, "the baseline itself"
    if answer == "baseline":
        pairs, diff, lower, upper = base_eps, 0.0, 0.0, 0.0
        calls, latency_ratio = float(args.base_steps), 1.0
    else:
        c, b = search.candidates[answer], search.evidence(answer)
        pairs, diff, lower, upper, calls = len(c.d), b.mean, b.lower, b.upper, float(c.calls)
        latency_ratio, latency_pairs, latency_note = latency(lines, answer, by_mode[answer]["speedup"])
    wins = {m: {x["episode"]: bool(x["success"]) for x in lines if x["mode"] == m} for m in ran}
    base_on_pairs = [wins["baseline"][i] for i in range(pairs) if i in wins.get("baseline", {})]
    check = monotonicity({m: w for m, w in wins.items() if m.startswith("static-")})
    schedule = {
        "fasa_schedule": FORMAT_VERSION,
        "mode": answer,
        "config": configs[answer].to_dict() if answer in configs else _baseline_config(args.base_steps),
        "task": args.task,
        "sampler": args.sampler,
        "base_steps": args.base_steps,
        "policy": {
            "path": str(args.eval_args().policy_dir),
            "weights_sha256": folder_sha256(args.eval_args().policy_dir),
            "weights": folder.run.get("weights"),
        },
        "evidence": {
            "margin_points": args.margin,
            "paired_difference": diff,
            "lower_bound": lower,
            "upper_bound": upper,
            "bounds": f"always-valid; lower at the answer's share of alpha ({search.candidates[answer].alpha:.4g}) "
            "of the family's 5 %, upper at 5 %"
            if answer != "baseline"
            else "the baseline itself",
            "plain_ci95": by_mode[answer]["success_diff_vs_baseline"]["ci95"] if answer != "baseline" else [0.0, 0.0],
            "pairs": pairs,
            "seeds": [args.seed, args.seed + pairs - 1],
            "success_rate": by_mode[answer]["success_rate"],
            "baseline_success_rate": sum(base_on_pairs) / len(base_on_pairs) if base_on_pairs else None,
            "mean_calls": calls,
            "step_ratio": args.base_steps / calls,
            "latency_ratio": latency_ratio,
            "latency_pairs": latency_pairs,
            "latency_note": latency_note,
            "episodes_spent": len(lines),
        },
        "search": {
            "procedure": PROCEDURE,
            "alpha": ALPHA,
            "block": args.block,
            "max_pairs": args.max_pairs,
            "max_episodes": args.max_episodes,
            "out_of_budget": search.out_of_budget,
            "bracket": [search.lo, search.hi],
            "candidates_declared": list(args.candidates),
        },
        "candidates": candidates,
        "monotonicity": {
            **check,
            "note": "paired differences between every two static schedules run, on their common episodes; a "
            "violation is a faster one whose plain 95 % interval lies above the slower one's",
        },
        "command": args.command(),
    }
    summary["tune"] = {"schedule": SCHEDULE_FILE, "answer": answer, "episodes": len(lines)}
    return schedule, summary


def latency(lines: list[dict], answer: str, overall: float) -> tuple[float, int, str]:
    """The baseline's mean request latency over the answer's, on the pairs whose two episodes ran in the same
    rounds (interleaved, as `fasa eval` runs modes, so that a shared machine's drift hits both alike). The search
    runs its candidates one after another; where no pair ran together, the ratio over all episodes, said so."""
    import numpy as np

    where = {(x["mode"], x["episode"]): k for k, x in enumerate(lines)}
    own = [k for (mode, _), k in where.items() if mode == answer]
    first, last = min(own), max(own)
    together = sorted(
        i for (mode, i), k in where.items() if mode == "baseline" and first <= k <= last and (answer, i) in where
    )
    if not together:
        return overall, 0, "over all episodes of both (they ran at different times: a shared machine's drift enters)"

    def mean_latency(mode: str) -> float:
        return float(np.mean([v for i in together for v in lines[where[(mode, i)]]["latency_ms"]]))

    ratio = mean_latency("baseline") / mean_latency(answer)
    return ratio, len(together), "on the pairs whose baseline and answer episodes ran in the same rounds"


def _baseline_config(base_steps: int) -> dict:
    from fasa.modes import mode_config

    return mode_config("baseline", base_steps, None).to_dict()


def _write(folder, schedule: dict, summary: dict) -> None:
    from fasa.tuning.schedule import SCHEDULE_FILE, write_schedule

    write_schedule(folder.path / SCHEDULE_FILE, schedule)
    plot(schedule, summary, folder.path / SCHEDULE_PLOT)
    folder.write_summary(summary)  # last: a folder with a summary is finished


def plot(schedule: dict, summary: dict, path: Path) -> None:
    """Left: success against mean denoiser calls per request for every mode run (each on its own episodes),
    the answer marked. Right: what decides, the paired difference to the baseline on the same episodes with
    its always-valid lower bound, against the -margin line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fasa.stats import wilson_interval

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 4.2))
    margin = schedule["evidence"]["margin_points"]
    for mode, m in summary["modes"].items():
        wins = round(m["success_rate"] * m["episodes"])
        lo, hi = wilson_interval(wins, m["episodes"])
        c = schedule["candidates"].get(mode, {})
        color = "tab:blue" if mode == "baseline" else "tab:green" if c.get("kept") else "tab:gray"
        y = 100 * m["success_rate"]
        errors = [[100 * max(0.0, m["success_rate"] - lo)], [100 * max(0.0, hi - m["success_rate"])]]
        ax.errorbar(m["mean_steps"], y, yerr=errors, fmt="o", color=color, capsize=2)
        ax.annotate(f"{mode} ({m['episodes']})", (m["mean_steps"], y), fontsize=6, xytext=(3, 3),
                    textcoords="offset points")  # fmt: skip
        if c:
            diff, lower = 100 * c["paired_difference"], 100 * max(c["lower_bound"], -0.25)
            bx.errorbar(
                c["mean_calls"],
                diff,
                yerr=[[max(0.0, diff - lower)], [max(0.0, lower - diff)]],
                fmt="o",
                color=color,
                capsize=2,
            )
            bx.annotate(f"{mode} ({c['pairs']} pairs)", (c["mean_calls"], diff), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")  # fmt: skip
    chosen = summary["modes"][schedule["mode"]]
    ax.plot(chosen["mean_steps"], 100 * chosen["success_rate"], marker="*", markersize=16, color="tab:red",
            linestyle="none", label=f"chosen: {schedule['mode']}")  # fmt: skip
    base = summary["modes"]["baseline"]["success_rate"]
    ax.axhline(
        100 * base - margin, color="tab:red", linewidth=0.6, linestyle="--", label=f"baseline - {margin:g} points"
    )
    e = schedule["evidence"]
    bx.plot(e["mean_calls"], 100 * e["paired_difference"], marker="*", markersize=16, color="tab:red",
            linestyle="none", label=f"chosen: {schedule['mode']}")  # fmt: skip
    bx.axhline(-margin, color="tab:red", linewidth=0.6, linestyle="--", label=f"-{margin:g} points (kept above)")
    bx.axhline(0, color="k", linewidth=0.4)
    ax.set_xlabel("mean denoiser calls per request")
    ax.set_ylabel("success (%), Wilson 95 % interval; (episodes)")
    bx.set_xlabel("mean denoiser calls per request")
    bx.set_ylabel("paired difference (points), whisker: always-valid lower bound")
    fig.suptitle(f"fasa tune: {schedule['task']} {schedule['sampler']} K={schedule['base_steps']}", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    bx.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_schedule(schedule: dict) -> str:
    """What `fasa tune` prints at the end."""
    e = schedule["evidence"]
    rows = [
        f"{schedule['task']}  {schedule['sampler']} K={schedule['base_steps']}  margin {e['margin_points']:g} points",
        f"{'candidate':<28}{'status':<46}{'pairs':>6}{'calls':>7}{'diff':>8}{'lower':>8}",
    ]
    for name, c in schedule["candidates"].items():
        calls = f"{c['mean_calls']:.1f}" if c["mean_calls"] is not None else "-"
        rows.append(
            f"{name:<28}{c['status'][:45]:<46}{c['pairs']:>6}{calls:>7}{100 * c['paired_difference']:>+8.1f}"
            f"{100 * c['lower_bound']:>+8.1f}"
        )
    rows.append(
        f"chosen: {schedule['mode']} ({e['mean_calls']:.1f} calls, step ratio {e['step_ratio']:.2f}x, latency ratio "
        f"{e['latency_ratio']:.2f}x), paired difference {100 * e['paired_difference']:+.1f} points, lower bound "
        f"{100 * e['lower_bound']:+.1f}, over {e['pairs']} pairs; {e['episodes_spent']} episodes in all"
    )
    return "\n".join(rows)


__all__ = ["PROCEDURE", "TuneArgs", "default_adaptive", "format_schedule", "plot", "results", "tune"]
