"""The report's PNG figures; matplotlib is imported only when one is drawn."""

from __future__ import annotations

from pathlib import Path

from fasa.modes import is_adaptive, parse_mode
from fasa.reporting.labels import run_label


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_episode(lines: list[dict], mode: str, episode: int, path: Path, title: str) -> Path:
    """The paper's Fig. 3: steps per request within the [s_min, s_max] band, and the signals below."""
    plt = _pyplot()
    matches = [x for x in lines if x["mode"] == mode and x["episode"] == episode]
    if not matches:
        raise ValueError(f"no episode {episode} of mode {mode!r} in the results")
    ep = matches[0]
    t = list(range(len(ep["steps"])))

    def clean(values):
        return [float("nan") if v is None else v for v in values]

    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True, height_ratios=[2, 1, 1, 1])
    axes[0].fill_between(t, ep["s_min"], ep["s_max"], alpha=0.25, step="mid", label="[s_min, s_max]")
    axes[0].step(t, ep["steps"], where="mid", color="C3", label="steps")
    axes[0].set_ylabel("denoising steps")
    axes[0].legend(loc="upper right")
    axes[0].set_title(
        f"{title}: {mode}, episode {episode} (seed {ep['seed']}, {'success' if ep['success'] else 'failure'})"
    )
    axes[1].plot(t, ep["force_norm"], color="C1")
    axes[1].set_ylabel("|F| (N)")
    axes[2].plot(t, clean(ep["delta_vision"]), color="C2", label="δ vision")
    axes[2].plot(t, clean(ep["delta_force"]), color="C1", ls="--", label="δ force")
    axes[2].set_ylabel("δ = −cos")
    axes[2].legend(loc="upper right")
    axes[3].plot(t, clean(ep["motion_index"]), color="C4")
    axes[3].set_ylabel("MotionIndex")
    axes[3].set_xlabel("action request")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_success_latency(summary: dict, path: Path) -> Path:
    """Success against mean latency: each mode a point, the static budgets joined as a curve."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    static = []
    for mode, m in summary["modes"].items():
        x, y = m["latency_ms"]["mean"], 100 * m["success_rate"]
        lo, hi = (100 * v for v in m["success_ci95"])
        if parse_mode(mode).kind in ("static", "static-match"):
            static.append((x, y, m.get("static_steps") or mode))
            ax.errorbar(
                x, y, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="s", color="gray", alpha=0.6, capsize=2
            )
            continue
        ax.errorbar(x, y, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="o", capsize=3, label=mode)
    if "baseline" in summary["modes"]:
        b = summary["modes"]["baseline"]
        static.append((b["latency_ms"]["mean"], 100 * b["success_rate"], summary["base_steps"]))
    if len(static) > 1:
        static.sort()
        ax.plot([s[0] for s in static], [s[1] for s in static], color="gray", ls="--", label="static budgets")
        for x, y, n in static:
            ax.annotate(f"N={n}", (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7, color="gray")
    ax.set_xlabel("mean latency per request (ms)")
    ax.set_ylabel("success %")
    ax.set_title(f"{run_label(summary)}, {summary['sampler']} K={summary['base_steps']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_knee(summary: dict, path: Path) -> Path:
    """Success against mean denoiser calls per request: the static curve and the adaptive points, 95 % intervals."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    static = []
    for mode, m in summary["modes"].items():
        x, y = m["mean_steps"], 100 * m["success_rate"]
        lo, hi = (100 * v for v in m["success_ci95"])
        if is_adaptive(mode):
            ax.errorbar(x, y, yerr=[[max(0.0, y - lo)], [max(0.0, hi - y)]], fmt="o", capsize=3, label=mode)
        else:
            static.append((x, y, lo, hi))
    static.sort()
    if static:
        xs, ys = [s[0] for s in static], [s[1] for s in static]
        ax.fill_between(xs, [s[2] for s in static], [s[3] for s in static], color="gray", alpha=0.2)
        ax.plot(xs, ys, "s--", color="gray", label="static N (and the baseline K)")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("mean denoiser calls per request")
    ax.set_ylabel("success %")
    ax.set_title(
        f"{run_label(summary)}, {summary['sampler']} K={summary['base_steps']}, {summary['episodes']} episodes"
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
