"""The end of a load-test sweep (``fasa loadtest --summarize``): its reports tabled per configuration and number
of robots, with the most robots each configuration serves within a latency budget."""

from __future__ import annotations

import json
from pathlib import Path

from fasa.errors import UsageError
from fasa.io import write_json_atomic


def summarize_results(folder: Path, budget_ms: float = 200.0) -> dict:
    """The sweep's table: per configuration (a subfolder of ``clients-N.json`` reports) and N, the
    requests per second and latency percentiles, and the most robots served with p95 <= ``budget_ms``,
    no errors and at least 95 % of the paced request rate.

    Writes ``summary.json`` (atomically), ``summary.md`` and, with matplotlib, ``latency_p95.png``.
    """
    folder = Path(folder)
    configurations = {}
    for path in sorted(folder.glob("*/clients-*.json")):
        report = json.loads(path.read_text())
        configurations.setdefault(path.parent.name, {})[int(report["clients"])] = report
    if not configurations:
        raise UsageError(f"{folder}: no load-test reports (*/clients-N.json)")
    table = {}
    for name, reports in configurations.items():
        rows, served, chain = {}, 0, True
        for clients in sorted(reports):
            r = reports[clients]
            rate = r.get("rate_hz_per_robot")
            demanded = clients * rate if rate else None
            keeps_up = demanded is None or r["requests_per_s"] >= 0.95 * demanded
            p95 = r["latency_ms"]["p95"]
            ok = r["errors"] == 0 and p95 is not None and p95 <= budget_ms and keeps_up
            # served: the largest N up to which every point of the sweep was ok
            chain = chain and ok
            served = clients if chain else served
            rows[clients] = {
                "requests_per_s": r["requests_per_s"],
                "latency_ms": r["latency_ms"],
                "errors": r["errors"],
                "steps_mean": r["steps_per_request"]["mean"],
                "batch_mean": r["server"]["batch_mean"],
                "ok": ok,
            }
        table[name] = {"clients": rows, f"robots_at_p95_under_{budget_ms:g}_ms": served}
    summary = {"budget_ms": budget_ms, "configurations": table}
    write_json_atomic(folder / "summary.json", summary)
    counts = sorted({c for t in table.values() for c in t["clients"]})
    lines = [
        f"p95 latency in ms (requests per second) per number of robots; last column: the most robots "
        f"served with p95 <= {budget_ms:g} ms, no errors and the paced rate kept",
        "",
        "| configuration | steps/request | " + " | ".join(f"{c} robots" for c in counts) + " | robots served |",
        "|---|---|" + "---|" * len(counts) + "---|",
    ]
    for name, t in table.items():
        rows = t["clients"]
        steps = next((row["steps_mean"] for row in rows.values() if row["steps_mean"] is not None), None)
        cells = [
            f"{rows[c]['latency_ms']['p95']} ({rows[c]['requests_per_s']:.1f})" if c in rows else "" for c in counts
        ]
        served = t[f"robots_at_p95_under_{budget_ms:g}_ms"]
        lines.append(f"| {name} | {steps} | " + " | ".join(cells) + f" | {served} |")
    (folder / "summary.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return summary
    figure, axis = plt.subplots(figsize=(7, 4.5))
    for name, t in table.items():
        xs = sorted(t["clients"])
        axis.plot(xs, [t["clients"][x]["latency_ms"]["p95"] for x in xs], marker="o", label=name,
                  linestyle="-" if "batch1" not in name else "--")  # fmt: skip
    axis.axhline(budget_ms, color="grey", linewidth=0.8)
    axis.set_xscale("log", base=2)
    axis.set_yscale("log")
    axis.set_xlabel("simulated robots")
    axis.set_ylabel("p95 latency (ms)")
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(folder / "latency_p95.png", dpi=120)
    plt.close(figure)
    return summary


__all__ = ["summarize_results"]
