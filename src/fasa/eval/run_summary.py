"""The summary.json of a `fasa eval` run: :func:`fasa.eval.summary.summarize`'s numbers of its episodes and
what the run records beside them (engine, workers, rollout, weights, the modes' configurations, a server's
own timing).
"""

from __future__ import annotations

import numpy as np

from fasa.eval.args import EvalArgs
from fasa.eval.summary import summarize
from fasa.modes import mode_config
from fasa.results_io import ENGINE_KEY


def eval_summary(lines: list[dict], run: dict, args: EvalArgs, meta: dict, wall_time_s: float) -> dict:
    """The summary of a finished run: ``run`` is its run.json, ``meta`` what it read of the policy."""
    from fasa.envs.registry import horizon

    stats = meta.get("fasa_stats")
    summary = summarize(lines, run)
    summary["wall_time_s"] = wall_time_s
    summary["workers"] = args.workers  # wall time depends on it; kept out of run.json so resuming with more works
    summary["backend"] = args.backend
    image_size = meta.get("config", {}).get("image_size")
    summary["observation"] = f"rgb{image_size}" if image_size else "state"
    # latencies depend on it; lines written before the option existed ran eagerly
    engines = {line.get("engine", "traced" if line.get("traced", False) else "eager") for line in lines}
    summary[ENGINE_KEY] = next(iter(engines)) if len(engines) == 1 else f"mixed ({' and '.join(sorted(engines))})"
    summary["rollout"] = run.get("rollout", 1)
    if run.get("weights") is not None:  # exactly which weights the summary measured
        summary["weights"] = run["weights"]
    if run.get("schedule_sha256"):  # exactly which schedule files its schedule:PATH modes ran
        summary["schedule_sha256"] = run["schedule_sha256"]
    if args.policy_format != "fasa":
        summary["policy_format"] = args.policy_format
    summary["max_episode_steps"] = args.max_episode_steps or horizon(args.task)
    summary["mode_configs"] = {
        mode: mode_config(mode, args.base_steps, stats, summary["modes"].get(mode, {}).get("static_steps")).to_dict()
        for mode in args.modes
        if mode in summary["modes"]
    }
    if args.server is not None:  # latency_ms is the round trip there; the server's own times beside it
        summary["server"] = {
            "policy": args.served["policy"],
            "mode": args.served["mode"],
            "timing_ms": server_timing(lines),
        }
        summary["mode_configs"] = {mode: args.served["fasa_config"] for mode in summary["modes"]}
    return summary


def server_timing(lines: list[dict]) -> dict:
    """Per mode, the round trip a client measured beside the server's own infer and queue times (ms)."""
    timing: dict[str, dict] = {}
    for mode in sorted({line["mode"] for line in lines}):
        chosen = [line for line in lines if line["mode"] == mode]
        entry = {}
        for key, name in (
            ("latency_ms", "round_trip_ms"),
            ("server_infer_ms", "infer_ms"),
            ("server_queue_ms", "queue_ms"),
        ):
            values = np.array([x for line in chosen for x in line.get(key, []) if x is not None], dtype=float)
            if len(values):
                entry[name] = {
                    "mean": float(values.mean()),
                    "median": float(np.median(values)),
                    "p95": float(np.percentile(values, 95)),
                }
        timing[mode] = entry
    return timing


__all__ = ["eval_summary", "server_timing"]
