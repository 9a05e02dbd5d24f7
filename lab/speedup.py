"""What a user gets: each shipped policy's confirmed tuned schedule on the default engine against what they run
today, the policy's reference budget on traced torch (results/speedup/speedup.json and the README's headline block).

Per policy with a committed, confirmed `fasa tune` schedule (results/tune/*/schedule.json):

* success: the schedule's confirmation, the tuned schedule beside the baseline on fresh paired seeds that no decision
  of the search saw (one engine for both, interleaved pair by pair);
* latency: one request (encode + the denoiser calls) of the baseline at K on traced torch and of the tuned schedule at
  its N on the engine ``auto`` picks on this machine, timed in interleaved rounds in one process (medians; a shared
  machine's drift hits both alike); the compound speedup is their ratio, shown beside its two factors, the step
  ratio K / N and the engine's per-request ratio to traced at N.

    python -m lab.speedup --readme README.md      # measures, writes the JSON and the README block
    python -m lab.speedup --table                 # the block from the committed JSON, measuring nothing
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

OUT = Path("results/speedup/speedup.json")
BLOCK = "speedup"
TUNE_ROOT = Path("results/tune")


def _request_ms(policy, encoding_of, steps: int, rounds: int) -> list[float]:
    import torch

    times = []
    for r in range(rounds):
        generator = torch.Generator().manual_seed(r)
        start = time.perf_counter()
        policy.generate(encoding_of(policy), steps, generator=generator)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def measure_policy(schedule_path: Path, rounds: int, threads: int = 1) -> dict:
    import numpy as np
    import torch

    from fasa.eval.default_engine import measured_fastest
    from fasa.policies.formats import policy_format
    from fasa.schedule_file import read_schedule

    torch.set_num_threads(threads)
    schedule = read_schedule(schedule_path)
    folder = schedule.policy
    n = schedule.config.max_steps if schedule.mode.startswith("static-") else None
    if n is None:
        raise SystemExit(f"{schedule_path}: only a static schedule has one N per request ({schedule.mode})")
    load = policy_format("fasa").load
    engine = measured_fastest(folder, schedule.sampler, schedule.base_steps, threads=threads)
    today = load(folder, schedule.sampler, schedule.base_steps)
    today.use_engine("traced")
    fasa = load(folder, schedule.sampler, schedule.base_steps)
    fasa.use_engine(engine)
    c = today.config
    if c.image_size is not None:
        raise SystemExit(f"{folder}: a camera policy's request needs frames; not measured here")
    state = np.zeros((c.obs_horizon, c.obs_dim), dtype=np.float32)

    def encoding_of(policy):
        return policy.encode(state)

    for policy, steps in ((today, schedule.base_steps), (fasa, n), (today, n)):
        _request_ms(policy, encoding_of, steps, 3)  # warm-up: the first calls build kernels
    ms = {"today": [], "fasa": [], "traced_at_n": []}
    for _ in range(rounds):  # interleaved, one request each at a time
        ms["today"] += _request_ms(today, encoding_of, schedule.base_steps, 1)
        ms["fasa"] += _request_ms(fasa, encoding_of, n, 1)
        ms["traced_at_n"] += _request_ms(today, encoding_of, n, 1)
    median = {key: statistics.median(values) for key, values in ms.items()}
    confirmation = schedule.data["confirmation"]
    last = confirmation["attempts"][-1] if confirmation["attempts"] else None
    return {
        "schedule": str(schedule_path),
        "policy": folder,
        "task": schedule.data["task"],
        "reference": f"{schedule.sampler}-{schedule.base_steps}",
        "mode": schedule.mode,
        "engine": engine,
        "threads": threads,
        "rounds": rounds,
        "request_ms": median,
        "step_ratio": schedule.base_steps / n,
        "engine_ratio": median["traced_at_n"] / median["fasa"],
        "compound": median["today"] / median["fasa"],
        "confirmation": last,
    }


def measure(rounds: int) -> dict:
    from fasa.provenance import provenance
    from fasa.schedule_file import read_schedule

    rows = []
    for path in sorted(TUNE_ROOT.glob("*/schedule.json")):
        schedule = read_schedule(path)
        if not schedule.confirmed or not schedule.mode.startswith("static-"):
            print(f"{path}: {'not confirmed' if not schedule.confirmed else schedule.mode}; left out")
            continue
        try:
            rows.append(measure_policy(path, rounds))
        except SystemExit as why:
            print(why)
            continue
        print(f"{path}: {rows[-1]['compound']:.2f}x")
    return {"rows": rows, "provenance": provenance(), "command": "python -m lab.speedup --readme README.md"}


def table(result: dict) -> str:
    from lab.tuned import _label

    lines = [
        "| policy | today: reference on traced torch | fasa: confirmed schedule, engine | step ratio | engine ratio "
        "| **compound speedup** | success, fasa (today) on fresh seeds | paired difference [95 % CI] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        c = r["confirmation"]
        lo, hi = (100 * x for x in c["ci95"])
        lines.append(
            f"| {_label(r)} | {r['reference']}, {r['request_ms']['today']:.1f} ms | {r['mode']}, {r['engine']}, "
            f"{r['request_ms']['fasa']:.1f} ms | {r['step_ratio']:.2f}x | {r['engine_ratio']:.2f}x "
            f"| **{r['compound']:.2f}x** | {100 * c['success_rate']:.0f} % ({100 * c['baseline_success_rate']:.0f} %) "
            f"| {100 * c['paired_difference']:+.1f} [{lo:+.1f}, {hi:+.1f}] on {c['pairs']} pairs |"
        )
    at4 = sum(r["compound"] >= 4 for r in result["rows"])
    at8 = sum(r["compound"] >= 8 for r in result["rows"])
    lines += [
        "",
        f"Per-request latency, medians of {result['rows'][0]['rounds'] if result['rows'] else 0} interleaved rounds "
        f"in one process, one thread, on {result['provenance'].get('cpu', '?')} shared with other runs (read the "
        f"ratios; the milliseconds are a loaded machine's) ({at4} of {len(result['rows'])} at "
        f"4x or more, {at8} at 8x or more); success from each schedule's confirmation. From "
        "`results/speedup/speedup.json` (`python -m lab.speedup --readme README.md`).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=60, help="interleaved rounds per policy")
    parser.add_argument("--readme", type=Path, default=None, help="a README with a 'fasa report speedup' block")
    parser.add_argument("--table", action="store_true", help="only rewrite the block from the committed JSON")
    args = parser.parse_args(argv)
    from fasa.io import write_json_atomic
    from fasa.reporting.pages import check_block, write_block

    if args.readme is not None:
        check_block(args.readme, BLOCK)
    if args.table:
        result = json.loads(OUT.read_text())
    else:
        result = measure(args.rounds)
        OUT.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(OUT, result)
    print(table(result))
    if args.readme is not None:
        write_block(args.readme, table(result), OUT.parent, block=BLOCK)


if __name__ == "__main__":
    main()
