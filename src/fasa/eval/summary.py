"""From episodes to numbers: per mode success with its interval, steps, latency, paired differences.

Pure numpy, and a pure function of the episode lines and the run's request, so every
committed summary.json can be recomputed from its episodes.jsonl.
"""

from __future__ import annotations

import numpy as np

from fasa.stats import paired_between, wilson_interval


def _median_or_none(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _pooled(episodes: list[dict], key: str) -> np.ndarray:
    """One key's per-request values of every episode, pooled (requests, not episodes, are the unit)."""
    return np.array([x for e in episodes for x in e[key]], dtype=float)


def summarize(lines: list[dict], run: dict) -> dict:
    """The summary of a run: ``run`` gives the request (task, policy, sampler, base_steps, ..., modes)."""
    by_mode: dict[str, list[dict]] = {}
    for line in lines:
        by_mode.setdefault(line["mode"], []).append(line)
    for episodes in by_mode.values():
        episodes.sort(key=lambda e: e["episode"])
    base = by_mode.get("baseline")
    base_latency = float(_pooled(base, "latency_ms").mean()) if base else None
    base_steps = float(_pooled(base, "steps").mean()) if base else None
    modes = {}
    for mode in run["modes"]:
        episodes = by_mode.get(mode, [])
        if not episodes:
            continue
        latency = _pooled(episodes, "latency_ms")
        steps = _pooled(episodes, "steps")
        successes = sum(bool(e["success"]) for e in episodes)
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
            "controller_us": float(np.median(_pooled(episodes, "controller_us"))),
            # lines from before encode_ms was recorded have none
            "encode_ms": _median_or_none([x for e in episodes for x in e.get("encode_ms", [])]),
            "speedup": base_latency / float(latency.mean()) if base_latency else None,
            "step_ratio": base_steps / float(steps.mean()) if base_steps else None,
            "requests": int(len(steps)),
        }
        if episodes[0].get("static_steps") is not None:
            entry["static_steps"] = episodes[0]["static_steps"]
        if base and mode != "baseline":
            entry["success_diff_vs_baseline"] = paired_between(lines, mode, "baseline")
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


def format_summary(summary: dict) -> str:
    """The table `fasa eval` prints at the end."""
    from fasa.modes import short_label

    rows = [
        f"{summary['task']}  sampler={summary['sampler']}  K={summary['base_steps']}  "
        f"episodes={summary['episodes']}  seed={summary['seed']}",
        f"{'mode':<26}{'success':>9}{'95% CI':>16}{'steps':>8}{'latency ms':>12}{'speedup':>9}{'step ratio':>11}",
    ]
    for mode, m in summary["modes"].items():
        ci = f"[{100 * m['success_ci95'][0]:.0f}, {100 * m['success_ci95'][1]:.0f}]"
        speedup = f"{m['speedup']:.2f}x" if m["speedup"] else "-"
        ratio = f"{m['step_ratio']:.2f}x" if m["step_ratio"] else "-"
        matched = f" (N={m['static_steps']})" if "static_steps" in m and mode.startswith("static-match") else ""
        label = short_label(mode) + matched
        rows.append(
            f"{label:<26}{100 * m['success_rate']:>8.1f}%{ci:>16}{m['mean_steps']:>8.1f}"
            f"{m['latency_ms']['mean']:>12.1f}{speedup:>9}{ratio:>11}"
        )
    return "\n".join(rows)


__all__ = ["format_summary", "summarize"]
