"""The simulated robots of `fasa loadtest`: N connections replaying recorded episodes against a policy server.

Each simulated robot is one connection: it replays episode after episode of a recording
(:mod:`fasa.serve.loadtest.recording`; robot i starts at episode i), sends ``reset`` at each episode's first
request and ``seed`` = ``request_seed(episode seed, request)`` (as ``fasa eval`` seeds requests), and
sends its next request when the reply has come and, with ``rate``, not before its next tick
(a robot asks for a chunk every act_horizon control steps). Requests in the first
``warmup`` seconds are not counted.

The report: requests per second, client-side latency p50/p95/p99, errors, steps per request,
and the server's queue and batch figures.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from dataclasses import dataclass, field

import numpy as np

from fasa.episodes import request_seed
from fasa.errors import UsageError
from fasa.serve.loadtest.recording import Episode
from fasa.serve.protocol import packb, unpackb


@dataclass
class RobotLog:
    latencies_ms: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    queue_ms: list[float] = field(default_factory=list)
    infer_ms: list[float] = field(default_factory=list)
    batch_mean: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    requests: int = 0
    """Replies counted (after the warm-up)."""


def _request(episode: Episode, index: int) -> dict:
    message = {
        "state": episode.state[index],
        "force": episode.force[index],
        "reset": index == 0,
        "seed": request_seed(episode.seed, index),
    }
    if episode.rgb is not None:
        message["rgb"] = episode.rgb[index]
    return message


async def _robot(
    number: int,
    url: str,
    episodes: list[Episode],
    start: float,
    counted_from: float,
    stop_at: float,
    rate: float,
    api_key: str | None,
    log: RobotLog,
    jitter: random.Random,
) -> None:
    from websockets.asyncio.client import connect

    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
    period = 1.0 / rate if rate > 0 else 0.0
    # robots do not tick in lockstep: each starts at a random phase of its period
    next_tick = start + (jitter.random() * period if period else 0.0)
    try:
        async with connect(url, compression=None, max_size=None, additional_headers=headers) as ws:
            meta = unpackb(await ws.recv())
            missing = set(meta["observation"]) - ({"state", "rgb"} if episodes[0].rgb is not None else {"state"})
            if missing:
                log.errors.append(f"the server wants {sorted(missing)}, which the recording lacks")
                return
            episode_index = number % len(episodes)
            while True:
                episode = episodes[episode_index]
                for index in range(len(episode)):
                    now = time.perf_counter()
                    if now >= stop_at:
                        return
                    if next_tick > now:
                        await asyncio.sleep(next_tick - now)
                    sent = time.perf_counter()
                    next_tick = max(next_tick + period, sent) if period else sent
                    await ws.send(packb(_request(episode, index)))
                    reply = await ws.recv()
                    done = time.perf_counter()
                    if sent < counted_from:
                        continue
                    if isinstance(reply, str):
                        log.errors.append(reply)
                        continue
                    reply = unpackb(reply)
                    log.requests += 1
                    log.latencies_ms.append((done - sent) * 1e3)
                    log.steps.append(int(reply["fasa"]["steps"]))
                    timing = reply["server_timing"]
                    log.queue_ms.append(float(timing.get("queue_ms", math.nan)))
                    log.infer_ms.append(float(timing.get("infer_ms", math.nan)))
                    log.batch_mean.append(float(timing.get("batch_mean", math.nan)))
                episode_index = (episode_index + 1) % len(episodes)
    except Exception as error:  # a robot whose connection fails counts as an error, the others go on
        log.errors.append(f"{type(error).__name__}: {error}")


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p95": None, "p99": None, "mean": None, "max": None}
    array = np.asarray(values)
    return {
        "p50": round(float(np.percentile(array, 50)), 2),
        "p95": round(float(np.percentile(array, 95)), 2),
        "p99": round(float(np.percentile(array, 99)), 2),
        "mean": round(float(array.mean()), 2),
        "max": round(float(array.max()), 2),
    }


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return round(float(np.mean(finite)), 3) if finite else None


async def run_loadtest(
    url: str,
    episodes: list[Episode],
    clients: int,
    duration: float,
    *,
    rate: float = 0.0,
    warmup: float = 1.0,
    api_key: str | None = None,
    seed: int = 0,
) -> dict:
    """Drive ``clients`` robots for ``warmup + duration`` seconds; returns the report."""
    if clients < 1 or duration <= 0 or warmup < 0 or rate < 0:
        raise UsageError(
            f"need --clients >= 1, --duration > 0, --warmup >= 0, --rate >= 0; got {clients}, {duration}, "
            f"{warmup}, {rate}"
        )
    if not episodes:
        raise UsageError("the recording holds no episodes")
    logs = [RobotLog() for _ in range(clients)]
    jitter = random.Random(seed)
    start = time.perf_counter()
    counted_from = start + warmup
    stop_at = counted_from + duration
    await asyncio.gather(
        *[
            _robot(i, url, episodes, start, counted_from, stop_at, rate, api_key, logs[i], jitter)
            for i in range(clients)
        ]
    )
    # the window runs to the last reply counted (a robot finishes its request in flight)
    elapsed = max(time.perf_counter(), stop_at) - counted_from
    latencies = [x for log in logs for x in log.latencies_ms]
    steps = [x for log in logs for x in log.steps]
    errors = [x for log in logs for x in log.errors]
    requests = sum(log.requests for log in logs)
    return {
        "url": url,
        "clients": clients,
        "duration_s": duration,
        "warmup_s": warmup,
        "rate_hz_per_robot": rate or None,
        "elapsed_s": round(elapsed, 3),
        "requests": requests,
        "requests_per_s": round(requests / elapsed, 3),
        "latency_ms": _percentiles(latencies),
        "errors": len(errors),
        "error_examples": sorted(set(errors))[:5],
        "steps_per_request": {
            "mean": round(float(np.mean(steps)), 3) if steps else None,
            "histogram": {str(k): int(v) for k, v in zip(*np.unique(steps, return_counts=True), strict=True)},
        },
        "server": {
            "queue_ms_mean": _mean([x for log in logs for x in log.queue_ms]),
            "infer_ms_mean": _mean([x for log in logs for x in log.infer_ms]),
            "batch_mean": _mean([x for log in logs for x in log.batch_mean]),
        },
        "per_robot_requests": [log.requests for log in logs],
    }


def format_report(report: dict) -> str:
    lat = report["latency_ms"]
    steps = report["steps_per_request"]["mean"]
    return (
        f"{report['clients']} robots, {report['requests']} requests in {report['elapsed_s']:.1f} s: "
        f"{report['requests_per_s']:.1f} req/s, latency p50 {lat['p50']} / p95 {lat['p95']} / p99 {lat['p99']} ms, "
        f"{report['errors']} errors, {steps} steps per request, mean batch {report['server']['batch_mean']}"
    )


__all__ = ["RobotLog", "format_report", "run_loadtest"]
