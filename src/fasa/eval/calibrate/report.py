"""calibration.png and the table printed after a calibration."""

from __future__ import annotations

import math
from pathlib import Path

from fasa.eval.calibrate.recommend import SAFE_TOLERANCE


def _plottable(value: float) -> float:
    return value if math.isfinite(value) else math.nan


def plot_calibration(result: dict, path: Path) -> Path:
    """Deviation / noise_spread against mean steps: static schedules as a curve, adaptive ones as points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = result["candidates"]
    fig, ax = plt.subplots(figsize=(6.5, 4.5))

    def errors(rows: list[dict]) -> list[list[float]] | None:
        if any(r["relative_mean_ci95"] is None for r in rows):
            return None
        return [
            [r["relative"]["mean"] - r["relative_mean_ci95"][0] for r in rows],
            [r["relative_mean_ci95"][1] - r["relative"]["mean"] for r in rows],
        ]

    static = sorted((row["mean_steps"], name) for name, row in table.items() if row["kind"] == "static")
    if static:
        rows = [table[name] for _, name in static]
        x = [r["mean_steps"] for r in rows]
        y = [_plottable(r["relative"]["mean"]) for r in rows]
        ax.errorbar(x, y, yerr=errors(rows), fmt="-s", color="gray", capsize=2, label="static-N")
        for xi, yi, (_, name) in zip(x, y, static, strict=True):
            ax.annotate(name.removeprefix("static-"), (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    for i, (name, row) in enumerate((n, r) for n, r in table.items() if r["kind"] == "adaptive"):
        ax.errorbar(
            row["mean_steps"],
            _plottable(row["relative"]["mean"]),
            yerr=errors([row]),
            fmt="o",
            color=f"C{i}",
            capsize=3,
            label=name,
        )
    ax.axhline(result["tolerance"], color="C3", ls="--", lw=1, label=f"tolerance {result['tolerance']:g}")
    recommended = result["recommended"]
    if recommended["candidate"] in table:
        ax.plot(
            recommended["mean_steps"], recommended["relative_deviation"], marker="*", ms=16, mfc="none",
            mec="k", ls="none", label=f"recommended: {recommended['candidate']}",
        )  # fmt: skip
    ax.set_xlabel("mean denoising steps per request")
    ax.set_ylabel("mean deviation from K steps / noise_spread")
    ax.set_title(
        f"{result['task']}, {result['sampler']} K={result['base_steps']}: {result['requests']} requests, "
        f"{len(result['demos']['seeds'])} recorded episodes",
        fontsize=9,
    )
    # linear up to the tolerance, logarithmic above: the few-step schedules deviate by orders of
    # magnitude more than the ones near the line, which a linear axis would flatten onto it
    ax.set_yscale("symlog", linthresh=result["tolerance"])
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(result: dict) -> str:
    """The candidates sorted by mean steps, and the recommendations."""
    table = result["candidates"]
    width = max(len(name) for name in table) + 2
    header = (
        f"{'candidate':<{width}} {'steps':>6} {'dev mean':>9} {'median':>8} {'p95':>8} {'/spread':>8} {'95% CI':>13}"
    )
    lines = [
        f"{result['task']}, {result['sampler']} K={result['base_steps']}: {result['requests']} requests; "
        f"noise_spread {result['noise_spread']['mean']:.4f}, tolerance {result['tolerance']:g} x noise_spread",
        header,
        "-" * len(header),
    ]
    for name, row in sorted(table.items(), key=lambda item: (item[1]["mean_steps"], item[0])):
        d, ci = row["deviation"], row["relative_mean_ci95"]
        interval = f"{ci[0]:.2f}-{ci[1]:.2f}" if ci else "-"
        mark = " *" if row["within_tolerance"] else ""
        lines.append(
            f"{name:<{width}} {row['mean_steps']:>6.2f} {d['mean']:>9.4f} {d['median']:>8.4f} {d['p95']:>8.4f} "
            f"{row['relative']['mean']:>8.2f} {interval:>13}{mark}"
        )
    lines.append("-" * len(header))
    lines.append("* within tolerance")
    rows = {"fastest": result["range"]["fastest"], **{k: result[k] for k in ("best_static", "best_adaptive")}}
    rows["recommended"] = result["recommended"]
    for key, choice in rows.items():
        if choice is None:
            lines.append(f"{key + ':':<15} none within tolerance")
            continue
        lines.append(
            f"{key + ':':<15} {choice['candidate']} ({choice['mean_steps']:.2f} mean steps, "
            f"{choice['relative_deviation']:.2f} x noise_spread)"
        )
    lines.append(
        f"recommended is the range's safe end (upper 95 % end of the deviation <= {SAFE_TOLERANCE:g} x noise_spread); "
        "`fasa tune` measures the fastest schedule that keeps success in the simulator"
    )
    return "\n".join(lines)
