"""`fasa eval`: FASA against the fixed-step baseline, its ablations and static schedules.

Paired design: episode i runs on env seed ``seed + i`` in every mode, with the same sampler
noise per (episode, request), and modes are interleaved episode by episode so that drift of
a shared machine hits them alike. Every episode rebuilds its scene at reset, so it does not
depend on which episodes its worker ran before. ``static-match:MODE`` runs once MODE is
done, at MODE's measured mean steps. Every finished episode is appended to
``episodes.jsonl`` at once; a killed run started again resumes from it.

This module is the run itself; its arguments and request are :mod:`fasa.eval.args`, the summary it writes
:mod:`fasa.eval.run_summary`, the run folder's files :mod:`fasa.eval.results`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from fasa.config import FASAConfig
from fasa.errors import UsageError
from fasa.eval.args import EvalArgs
from fasa.eval.results import RUN_FILE, SUMMARY_FILE, RunFolder, open_run
from fasa.eval.run_summary import eval_summary
from fasa.eval.summary import format_summary
from fasa.modes import mode_config, parse_mode, runnable_configs
from fasa.policies.formats import policy_format


def load_policy_meta(args: EvalArgs) -> tuple[dict, int | None]:
    """What the run records of the policy (its format's ``describe``: for a fasa checkpoint its config.json) and the
    most steps its sampler may take (None: any), checked against the task and the sampler."""
    from fasa.envs.registry import suite_of

    entry = policy_format(args.policy_format)
    source = str(args.policy_dir)
    if entry.name == "fasa":  # a missing shipped checkpoint names where it was looked for
        from fasa.paths import require_policy, where_looked

        source = str(require_policy(args.policy_dir, None if args.policy is not None else where_looked(args.task)))
    meta, max_steps = entry.describe(source)
    trained_on = meta.get("training", {}).get("task")
    if trained_on is not None and trained_on not in (args.task, suite_of(args.task)):
        raise UsageError(f"{source} is a policy for {trained_on}, not {args.task} (pass its own --task)")
    return meta, max_steps


def _jobs(args: EvalArgs, modes: list[str], done: set, stats: dict | None, matched: dict[str, int]) -> list[dict]:
    """The episodes still to run, interleaved: episode 0 of every mode, then episode 1, ..."""
    jobs = []
    for i in range(args.episodes):
        for mode in modes:
            if (mode, i) in done:
                continue
            config = mode_config(mode, args.base_steps, stats, matched.get(mode))
            if args.server is not None:  # what the server runs (its own statistics), recorded as it is
                config = FASAConfig.from_dict(args.served["fasa_config"])
            jobs.append(
                {
                    "mode": mode,
                    "episode": i,
                    "seed": args.seed + i,
                    "config": config.to_dict(),
                    "static_steps": matched.get(mode) if mode in matched else parse_mode(mode).steps,
                    **args.timing(),  # delay and execution, where not today's 0 and sync
                }
            )
    return jobs


def matched_steps(lines: list[dict], target: str) -> int:
    """The N of static-match:TARGET: TARGET's mean steps per request, rounded (at least 1)."""
    steps = [x for line in lines if line["mode"] == target for x in line["steps"]]
    return max(1, int(round(float(np.mean(steps)))))


def evaluate(args: EvalArgs) -> dict:
    """Run (or resume) an evaluation and write episodes.jsonl and summary.json; returns the summary."""
    if args.server is not None:
        return _evaluate_through_server(args)
    meta, timesteps = load_policy_meta(args)
    from fasa.modes import check_schedule_modes

    check_schedule_modes(args.modes, args.sampler, args.base_steps, args.policy_dir, args.force)
    runnable_configs(args.modes, args.base_steps, meta.get("fasa_stats"), timesteps)  # before a run folder exists
    from fasa.io import weights_digest

    request = args.request()
    _check_same_schedules(args.out_dir, request)
    # this process is its one writer
    from fasa.eval.default_engine import run_engine

    folder: RunFolder = open_run(args.out_dir, request, run_engine(args), weights_digest(args.policy_dir))
    try:
        return _evaluate_in(folder, args, meta)
    finally:
        folder.release()


def _check_same_schedules(out: Path, request: dict) -> None:
    """A run folder not finished whose run.json records other schedule files' digests than the files hold now
    is refused before anything is written: resuming it would mix episodes of two schedules."""
    run_path = Path(out) / RUN_FILE
    if not run_path.is_file() or (Path(out) / SUMMARY_FILE).exists():
        return
    try:
        recorded = json.loads(run_path.read_text()).get("schedule_sha256")
    except (OSError, ValueError, AttributeError):
        return  # open_run names what is wrong with the folder
    now = request.get("schedule_sha256", {})
    for mode, digest in (recorded or {}).items():  # runs from before the field record none
        if mode in now and now[mode] != digest:
            raise UsageError(
                f"{out} ran {mode} from a file with sha256 {digest[:12]}; it holds {now[mode][:12]} now "
                "(resuming would mix two schedules: choose another --out)"
            )


def _evaluate_through_server(args: EvalArgs) -> dict:
    """--server: the run's policy is the server's (its metadata stands for the checkpoint folder), read now."""
    from websockets.exceptions import ConnectionClosed

    from fasa.serve.client import ServerError, ServerTimeout
    from fasa.serve.protocol import one_line

    served = args.resolve_server()
    rgb = served["observation"].get("rgb")
    meta = {"fasa_stats": None, "config": {"image_size": rgb["shape"][1] if rgb else None}}
    folder: RunFolder = open_run(args.out_dir, args.request(), served.get("engine", "eager"), served.get("weights"))
    try:
        return _evaluate_in(folder, args, meta)
    except (ServerTimeout, ServerError, ConnectionClosed) as error:
        # a stalled, failing or vanished server stops the run in one line; the episodes so far stay (it resumes)
        text = error.message if isinstance(error, ServerError) else f"{type(error).__name__}: {error}"
        raise UsageError(one_line(f"--server {args.server}: {text}")) from None
    finally:
        folder.release()


def _evaluate_in(folder: RunFolder, args: EvalArgs, meta: dict) -> dict:
    from fasa.eval.backends import make_backend
    from fasa.eval.runner import worker_setup
    from fasa.io import append_json_line
    from fasa.modes import short_label
    from fasa.progress import progress

    stats = meta.get("fasa_stats")
    if folder.finished:
        print(f"{folder.path} is already finished; its summary is {folder.path / SUMMARY_FILE}")
        return json.loads((folder.path / SUMMARY_FILE).read_text())
    lines = folder.lines
    done = {(line["mode"], line["episode"]) for line in lines}

    setup = worker_setup(args, folder.run)
    direct = [m for m in args.modes if parse_mode(m).kind != "static-match"]
    later = [m for m in args.modes if parse_mode(m).kind == "static-match"]
    bar = progress(total=args.episodes * len(args.modes), initial=len(done), desc=f"eval {args.task}", unit="ep")

    tally = {mode: [0, 0] for mode in args.modes}  # successes, episodes: the bar's running rates
    for line in lines:
        tally[line["mode"]][0] += bool(line["success"])
        tally[line["mode"]][1] += 1

    def run_phase(pool, jobs: list[dict]) -> None:
        with folder.episodes_path.open("a") as file:
            for line in pool.run(jobs):
                append_json_line(file, line)
                lines.append(line)
                tally[line["mode"]][0] += bool(line["success"])
                tally[line["mode"]][1] += 1
                bar.update(1)
                bar.set_postfix({short_label(m): f"{100 * won / ran:.0f}%" for m, (won, ran) in tally.items() if ran})

    started = time.time()
    try:
        with make_backend(args.backend, setup, args.workers, args.address) as pool:
            run_phase(pool, _jobs(args, direct, done, stats, {}))
            if later:
                matched = {mode: matched_steps(lines, parse_mode(mode).target) for mode in later}
                run_phase(pool, _jobs(args, later, done, stats, matched))
    finally:
        bar.close()
    summary = eval_summary(lines, folder.run, args, meta, round(time.time() - started, 1))
    folder.write_summary(summary)
    print("\n" + format_summary(summary))
    return summary


__all__ = ["EvalArgs", "evaluate", "load_policy_meta", "matched_steps"]
