"""`fasa tune`: the fastest schedule that keeps the fixed-K baseline's success, found in the simulator.

Candidates are every static N in 1..K-1 and adaptive modes (by default fasa-plus with a step
floor and the denoiser-consistency probe; any `fasa eval` mode name may be added). "Kept" is
`fasa eval`'s paired comparison against the baseline (same env seeds, same sampler noise): the
paired success difference's lower 95 % bound is at least ``-margin`` points. The search is
:mod:`fasa.tuning.sequential` (anytime-valid bisection: betting confidence sequences, alpha
split over the sets of candidates the search's first wrong keep can lie in, so the chance of
answering with a schedule that truly loses more than the margin stays under 5 % however many
looks the search takes).

Episodes run through `fasa eval`'s machinery: the same jobs, workers and Ray backends, every
finished episode appended to ``episodes.jsonl`` at once, the folder's writer lock, and a killed
run resumes by replaying its episodes through the search. The result folder holds
``schedule.json`` (read by `fasa eval --schedule`, `fasa serve --schedule`,
``FASARuntime.from_schedule`` and the LeRobot adapter), ``summary.json`` (`fasa eval`'s
summary of every mode run, with the search) and ``tune.png`` (success against mean calls,
the chosen point marked).

This module is the search's run loop; its arguments are :mod:`fasa.eval.tune_args`, what it writes of a
finished search :mod:`fasa.eval.tune_results`, its plot :mod:`fasa.eval.tune_plot`.
"""

from __future__ import annotations

import json

from fasa.errors import UsageError
from fasa.eval.tune_args import TuneArgs
from fasa.eval.tune_plot import plot
from fasa.eval.tune_results import format_schedule, results
from fasa.tuning.sequential import ALPHA

TUNE_KEYS = ("command", "candidates", "margin", "alpha", "block", "max_pairs", "max_episodes")
"""run.json fields beside `fasa eval`'s that a resumed tune run must repeat."""
CONFIRM_KEY = "confirm_pairs"
"""run.json's confirmation size; a run from before the confirmation has none, and gets it when it is confirmed."""
SCHEDULE_PLOT = "tune.png"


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
    from fasa.eval.evaluate import load_policy_meta
    from fasa.eval.results import open_run
    from fasa.io import weights_digest
    from fasa.modes import runnable_configs

    ev = args.eval_args()
    meta, timesteps = load_policy_meta(ev)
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
        CONFIRM_KEY: args.confirm_pairs,
    }
    from fasa.eval.default_engine import run_engine

    folder = open_run(args.out_dir, request, run_engine(ev), weights_digest(ev.policy_dir))
    try:
        changed = [key for key in TUNE_KEYS if folder.run.get(key) != request[key]]
        if CONFIRM_KEY in folder.run and folder.run[CONFIRM_KEY] != request[CONFIRM_KEY]:
            changed.append(CONFIRM_KEY)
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

    from fasa.eval.backends import make_backend
    from fasa.eval.runner import worker_setup
    from fasa.io import append_json_line
    from fasa.modes import mode_config, parse_mode
    from fasa.progress import progress
    from fasa.schedule_file import SCHEDULE_FILE
    from fasa.tuning.sequential import Search, resume

    if folder.finished:
        written = json.loads((folder.path / SCHEDULE_FILE).read_text())
        if "confirmation" in written or args.confirm_pairs == 0:
            print(f"{folder.path} is already finished; its schedule is {folder.path / SCHEDULE_FILE}")
            return written
        # a search that finished before tunes ended with a confirmation: confirm it now
        earlier = _reopen_to_confirm(folder, args.confirm_pairs, ev)
    else:
        earlier = {}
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

    bar = progress(total=args.max_episodes, initial=len(known), desc=f"tune {args.task}", unit="ep")
    started = time.time()
    with contextlib.ExitStack() as stack:
        pool = None

        def run(jobs: list[tuple[str, int]]) -> None:
            nonlocal pool
            if pool is None:
                pool = stack.enter_context(make_backend(args.backend, setup, args.workers, args.address))
            with folder.episodes_path.open("a") as file:
                for line in pool.run([job(m, i) for m, i in jobs]):
                    append_json_line(file, line)
                    lines.append(line)
                    known.update(_known([line]))
                    bar.update(1)

        try:
            while (step := resume(search, known)) is not None:
                lo, hi = step.bracket
                bar.set_description(f"tune {args.task} N in ({lo}, {hi}] testing {step.candidate}")
                bar.set_postfix(pairs=f"{step.candidate}:{step.stop}")
                run([j for j in step.jobs() if j not in known])
            confirmation = _confirmation(args, search)
            if confirmation is not None:
                bar.total = bar.n + 2 * args.confirm_pairs * len(confirmation.order)
                while (attempt := confirmation.advance({k: v[0] for k, v in known.items()})) is not None:
                    bar.set_description(f"tune {args.task} confirming {attempt.mode}")
                    bar.set_postfix(
                        seeds=f"{args.seed + attempt.start}-{args.seed + attempt.start + attempt.pairs - 1}"
                    )
                    run([j for j in attempt.jobs() if j not in known])
        finally:
            bar.close()
    schedule, summary = results(folder, args, search, lines, configs, confirmation)
    # a resumed run's wall time covers the episodes it ran; a reopened one adds its confirmation's to the search's
    summary["wall_time_s"] = round(earlier.get("wall_time_s", 0.0) + time.time() - started, 1)
    summary["episodes_run_in_wall_time"] = earlier.get("episodes_run_in_wall_time", 0) + len(lines) - ran_before
    summary["workers"] = args.workers
    summary["backend"] = args.backend
    _write(folder, schedule, summary)
    print("\n" + format_schedule(schedule))
    return schedule


def _confirmation(args: TuneArgs, search):
    """The confirmation of the search's answer (None with --confirm-pairs 0): the kept candidates to try, in order."""
    from fasa.tuning.confirmation import Confirmation, fallback_order

    if args.confirm_pairs == 0:
        return None
    kept = {  # as the search's answer: a kept candidate with fewer mean calls than K (an adaptive one may use more)
        n: c.calls
        for n, c in search.candidates.items()
        if c.status == "kept" and c.calls is not None and c.calls < args.base_steps
    }
    order = fallback_order(search.answer(), kept)
    return Confirmation(order, first_episode=args.max_pairs, pairs=args.confirm_pairs, margin=args.margin / 100)


def _reopen_to_confirm(folder, confirm_pairs: int, ev) -> dict:
    """Take the writer lock of a finished folder whose schedule has no confirmation, check that what would run now
    is what the search measured (the weights, the rollout, an engine asked for), and record the confirmation's size
    in its run.json; the search replays from its episodes, so its part of the schedule is rebuilt as it was.
    Returns the search's own wall time (the summary's), which the confirmation's adds to."""
    from fasa.eval.default_engine import run_engine
    from fasa.eval.results import RUN_FILE, SUMMARY_FILE, _take_writer_lock
    from fasa.eval.rollout import ROLLOUT_VERSION
    from fasa.io import weights_digest, write_json_atomic
    from fasa.results_io import recorded_engine

    recorded, now = folder.run.get("weights"), weights_digest(ev.policy_dir)
    if recorded is not None and recorded != now:
        raise UsageError(
            f"{folder.path} was searched with the weights {recorded}; {ev.policy_dir} holds {now} now "
            "(a confirmation must run the weights the search chose for: tune them anew in another --out)"
        )
    if folder.run.get("rollout", 1) != ROLLOUT_VERSION:
        raise UsageError(f"{folder.path} was searched with rollout {folder.run.get('rollout', 1)}; tune anew")
    asked, ran_on = run_engine(ev), recorded_engine(folder.run, "eager")
    if asked is not None and asked != ran_on:
        raise UsageError(
            f"{folder.path} was searched on the engine {ran_on}; leave --engine out to confirm it on the same one"
        )
    folder.lock = _take_writer_lock(folder.path)
    folder.run = {**folder.run, CONFIRM_KEY: confirm_pairs}
    write_json_atomic(folder.path / RUN_FILE, folder.run)
    summary = json.loads((folder.path / SUMMARY_FILE).read_text())
    keys = ("wall_time_s", "episodes_run_in_wall_time")
    # a summary from before it counted its episodes: its wall time covers episodes nobody knows, so none is added
    return {key: summary[key] for key in keys} if all(key in summary for key in keys) else {}


def _write(folder, schedule: dict, summary: dict) -> None:
    from fasa.schedule_file import SCHEDULE_FILE, write_schedule

    write_schedule(folder.path / SCHEDULE_FILE, schedule)
    plot(schedule, summary, folder.path / SCHEDULE_PLOT)
    folder.write_summary(summary)  # last: a folder with a summary is finished


__all__ = ["TuneArgs", "format_schedule", "tune"]
