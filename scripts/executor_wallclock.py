"""The real-time executor at wall-clock rate: does the robot ever wait for its policy?

A shipped policy drives its ManiSkill3 task through :class:`fasa.executor.AsyncExecutor`: the env steps as fast as
it can, paced by a control clock (20 Hz, ManiSkill3's control rate), while the policy computes the next chunk on the
executor's thread, each planned at D = ceil(latency / period) + margin from the latency it measured and inpainted
onto the actions the robot runs meanwhile (rtc). One torch thread, as the issue's latencies were measured.

    .venv/bin/python scripts/executor_wallclock.py        # 20 PickCube episodes: results/async/executor.json

Writes per episode its success, steps to success, ticks, stalls (ticks that found the queue empty), startup ticks,
the queue's bounds and the control loop's own overruns, and per request its latency, D, the ticks it took to arrive
and its seam jump; then the totals: stalls, success with its 95 % interval, the latency and D distribution. Episode i
runs env seed SEED + i with request noise ``fasa.episodes.request_seed``, the seeds ``fasa eval`` pairs its episodes
on, so its success stands beside the deterministic ``fasa eval --delay D --execution rtc`` run at the D it measured.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np

OUT = Path("results/async/executor.json")


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--policy", default=None, help="checkpoint folder (default checkpoints/TASK)")
    parser.add_argument("--sampler", default="ddim")
    parser.add_argument("--base-steps", type=int, default=16)
    parser.add_argument("--mode", default="baseline", help="a fasa eval mode (default: every request at K)")
    parser.add_argument("--engine", default="auto", help="fasa eval's default: the fastest measured here")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000, help="episode i runs env seed SEED + i")
    parser.add_argument("--hz", type=float, default=20.0, help="the control rate")
    parser.add_argument("--margin", type=int, default=None, help="ticks beyond the measured latency (default: 1)")
    parser.add_argument("--execution", default="rtc", choices=("rtc", "naive"))
    parser.add_argument("--out", type=Path, default=OUT)
    return parser.parse_args(argv)


def _episode(executor, env, seed: int) -> dict:
    """One episode at the executor's period from env seed ``seed``; its record."""
    import torch

    from fasa.episodes import request_seed
    from fasa.executor import Ticker, control_loop

    frames = deque([env.reset(seed)] * 2, maxlen=2)
    state = {"success": False, "steps_to_success": None, "steps": 0}

    def observe():
        return np.stack(frames), env.force()

    def apply(action) -> bool:
        step = env.step(action)
        frames.append(step.frame)
        state["steps"] += 1
        if step.success and not state["success"]:
            state["success"], state["steps_to_success"] = True, state["steps"]
        return step.done or step.success

    executor.reset(generator=lambda request: torch.Generator().manual_seed(request_seed(seed, request)))
    ticker = Ticker(executor.period)
    started = time.perf_counter()
    episode = control_loop(executor, observe, apply, ticker=ticker)
    wall = time.perf_counter() - started
    requests = [
        {
            "tick": r.tick,
            "delay": r.delay,
            "capped": r.capped,
            "latency_ms": _round(r.latency_ms),
            "arrived": r.arrived,
            "start": r.start,
            "steps": r.steps,
            "seam_jump": _round(r.seam_jump),
            "chunk_change": _round(r.chunk_change),
        }
        for r in episode.requests
    ]
    return {
        "seed": seed,
        "success": state["success"],
        "steps_to_success": state["steps_to_success"],
        "ticks": episode.ticks,
        "wall_s": round(wall, 3),
        "stalls": episode.stalls,
        "startup_ticks": episode.startup_ticks,
        "queue_min": episode.queue_min,
        "queue_max": episode.queue_max,
        "overruns": ticker.overruns,
        "requests": requests,
    }


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(float(value), digits)


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _summary(episodes: list[dict], executor) -> dict:
    from fasa.stats import wilson_interval

    successes = sum(e["success"] for e in episodes)
    low, high = wilson_interval(successes, len(episodes))
    arrived = [r for e in episodes for r in e["requests"] if r["arrived"] is not None]
    planned = [r for r in arrived if r["delay"] is not None]  # after each episode's first request
    latencies = [r["latency_ms"] for r in arrived]
    seams = [r["seam_jump"] for r in planned if r["seam_jump"] is not None]
    changes = [r["chunk_change"] for r in planned if r["chunk_change"] is not None]
    to_success = [e["steps_to_success"] for e in episodes if e["steps_to_success"] is not None]
    return {
        "episodes": len(episodes),
        "stalls": sum(e["stalls"] for e in episodes),
        "episodes_with_a_stall": sum(e["stalls"] > 0 for e in episodes),
        "startup_ticks": sum(e["startup_ticks"] for e in episodes),
        "success": successes / len(episodes),
        "success_95": [round(low, 4), round(high, 4)],
        "mean_steps_to_success": round(statistics.mean(to_success), 2) if to_success else None,
        "queue_min": min(e["queue_min"] for e in episodes if e["queue_min"] is not None),
        "queue_max": max(e["queue_max"] for e in episodes if e["queue_max"] is not None),
        "overruns": sum(e["overruns"] for e in episodes),
        "requests": len(arrived),
        "latency_ms": {
            "median": round(_percentile(latencies, 50), 2),
            "p95": round(_percentile(latencies, 95), 2),
            "max": round(max(latencies), 2),
        },
        "delay": dict(sorted(Counter(r["delay"] for r in planned).items())),
        "median_delay": statistics.median(r["delay"] for r in planned) if planned else None,
        "capped_requests": sum(r["capped"] for r in planned),
        "late_requests": sum(r["arrived"] > r["delay"] for r in planned),
        "arrived_ticks": dict(sorted(Counter(r["arrived"] for r in planned).items())),
        "mean_seam_jump": round(statistics.mean(seams), 4) if seams else None,
        "mean_chunk_change": round(statistics.mean(changes), 4) if changes else None,
        "delay_limit": executor.limit,
        "margin": executor.margin,
        "warm_up_latency_ms": round(executor.latencies_ms[0], 2) if executor.latencies_ms else None,
    }


def main(argv: list[str] | None = None) -> dict:
    args = _arguments(argv)
    import torch

    torch.set_num_threads(1)
    from fasa.envs.registry import make_adapter
    from fasa.executor import DEFAULT_MARGIN, AsyncExecutor
    from fasa.io import write_json_atomic
    from fasa.modes import mode_config
    from fasa.policies.diffusion_policy import DiffusionPolicy
    from fasa.provenance import provenance
    from fasa.runtime import FASARuntime

    folder = Path(args.policy or f"checkpoints/{args.task}")
    policy = DiffusionPolicy.load(folder)
    policy.use_sampler(args.sampler, args.base_steps)
    policy.use_engine(args.engine)
    runtime = FASARuntime(policy, mode_config(args.mode, args.base_steps, policy.fasa_stats))
    env = make_adapter(args.task)
    period = 1.0 / args.hz
    margin = DEFAULT_MARGIN if args.margin is None else args.margin
    load = os.getloadavg()
    episodes = []
    try:
        with AsyncExecutor(runtime, period, margin=margin, execution=args.execution, hold=env.hold_action) as executor:
            frame = env.reset(args.seed)
            executor.warm_up(np.stack([frame, frame]), env.force())
            for i in range(args.episodes):
                episodes.append(_episode(executor, env, args.seed + i))
                e = episodes[-1]
                print(
                    f"episode {i} seed {e['seed']}: success {e['success']}, {e['ticks']} ticks, "
                    f"{e['stalls']} stalls, queue [{e['queue_min']}, {e['queue_max']}]",
                    flush=True,
                )
    finally:
        env.close()
    result = {
        "what": "the real-time executor (fasa.executor) at wall-clock rate: stalls and success (issue #39, item 3)",
        "command": "python scripts/executor_wallclock.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "task": args.task,
        "policy": str(folder),
        "sampler": args.sampler,
        "base_steps": args.base_steps,
        "mode": args.mode,
        "engine": policy.engine,
        "engine_choices": {str(size): name for size, name in policy.engine_choices.items()},
        "execution": args.execution,
        "hz": args.hz,
        "seed": args.seed,
        "torch_threads": torch.get_num_threads(),
        "load_average_at_start": [round(x, 2) for x in load],
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
        "provenance": provenance(),
        "summary": _summary(episodes, executor),
        "episodes": episodes,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)
    s = result["summary"]
    print(
        f"{s['episodes']} episodes at {args.hz:g} Hz: {s['stalls']} stalls, success {s['success']:.0%} "
        f"{s['success_95']}, latency median {s['latency_ms']['median']} ms (max {s['latency_ms']['max']}), "
        f"D {s['delay']}; wrote {args.out}"
    )
    return result


if __name__ == "__main__":
    main()
