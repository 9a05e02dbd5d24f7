"""tune.png: what a `fasa tune` search ran and what decided it."""

from __future__ import annotations

from pathlib import Path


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


__all__ = ["plot"]
