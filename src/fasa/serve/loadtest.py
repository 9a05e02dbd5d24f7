"""`fasa loadtest`: N simulated robots replaying recorded episodes against a policy server.

A recording (:func:`record_episodes`) holds demonstration episodes as a robot would send them:
per action request the observation window (``obs_horizon`` frames, the first frame repeated
at the episode's start, as ``fasa eval`` stacks them) and the fingers' contact forces,
replayed in the real simulator from the motion-planned demonstrations (``fasa data``), which
record no forces themselves. Each simulated robot is one connection: it replays episode after
episode (robot i starts at episode i), sends ``reset`` at each episode's first request and
``seed`` = ``request_seed(episode seed, request)`` (as ``fasa eval`` seeds requests), and
sends its next request when the reply has come and, with ``rate``, not before its next tick
(a robot asks for a chunk every act_horizon control steps). Requests in the first
``warmup`` seconds are not counted.

The report: requests per second, client-side latency p50/p95/p99, errors, steps per request,
and the server's queue and batch figures.

:func:`start_server` and :func:`stop_server` run one configuration's `fasa serve` as a child
process (``fasa loadtest --serve``), so that an experiment file can name a whole load-test sweep
as data: a server per configuration, on a free loopback port, stopped with SIGTERM as a
deployment stops it, and its log kept where it failed.
"""

from __future__ import annotations

import asyncio
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fasa.errors import UsageError
from fasa.serve.protocol import packb, unpackb

RECORDING_FORMAT = 1


@dataclass
class Episode:
    seed: int
    """The env seed of the demonstration (request seeds derive from it)."""
    state: np.ndarray
    """(requests, obs_horizon, obs_dim) float32."""
    force: np.ndarray
    """(requests, 6) float64, newtons."""
    rgb: np.ndarray | None = None
    """(requests, obs_horizon, H, W, 3) uint8, for a camera policy."""

    def __len__(self) -> int:
        return len(self.state)


def save_episodes(path: Path, episodes: list[Episode], meta: dict) -> None:
    """Episodes as one compressed npz (written to a temporary name first, then renamed)."""
    import json
    import os

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "format": np.array(RECORDING_FORMAT),
        "meta": np.array(json.dumps(meta)),
        "seed": np.array([e.seed for e in episodes], dtype=np.int64),
        "length": np.array([len(e) for e in episodes], dtype=np.int64),
        "state": np.concatenate([e.state for e in episodes]).astype(np.float32),
        "force": np.concatenate([e.force for e in episodes]).astype(np.float64),
    }
    if episodes and episodes[0].rgb is not None:
        arrays["rgb"] = np.concatenate([e.rgb for e in episodes]).astype(np.uint8)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_episodes(path: Path) -> tuple[list[Episode], dict]:
    """The episodes of a recording and its metadata; a missing or foreign file is a UsageError."""
    import json

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no recording (make one with scripts/record_serve_episodes.py)")
    try:
        data = np.load(path, allow_pickle=False)  # never unpickle
        if int(data["format"]) != RECORDING_FORMAT:
            raise UsageError(f"{path}: recording format {int(data['format'])}, expected {RECORDING_FORMAT}")
        meta = json.loads(str(data["meta"]))
        bounds = np.cumsum(np.concatenate([[0], data["length"]]))
        state, force = data["state"], data["force"]
        rgb = data["rgb"] if "rgb" in data.files else None
        episodes = [
            Episode(seed=int(seed), state=state[a:b], force=force[a:b], rgb=None if rgb is None else rgb[a:b])
            for seed, a, b in zip(data["seed"], bounds[:-1], bounds[1:], strict=True)
        ]
    except (KeyError, ValueError, OSError) as error:
        raise UsageError(f"{path}: not a fasa loadtest recording ({error})") from None
    return episodes, meta


def record_episodes(
    demos: Path, task: str, obs_horizon: int, act_horizon: int, episodes: int | None = None
) -> tuple[list[Episode], dict]:
    """Replay ``fasa data`` demonstrations in the simulator, one request every ``act_horizon`` steps.

    Each demonstration's actions run open-loop from its own env seed (scene rebuilt at reset,
    as in ``fasa eval``); at every request the last ``obs_horizon`` state observations and the
    fingers' contact forces are kept.
    """
    import json
    from collections import deque

    from fasa.data.demos import META_FILE, load_demos
    from fasa.envs.maniskill import finger_forces, flat_obs, make_env
    from fasa.eval.rollout import reset_episode

    demos = Path(demos)
    _, actions, meta = load_demos(demos)
    listing = json.loads((demos / meta["file"]).with_suffix(".json").read_text())["episodes"]
    seeds = [int(e["episode_seed"]) for e in listing if e.get("success", True)]
    if episodes is not None:
        seeds, actions = seeds[:episodes], actions[:episodes]
    env = make_env(task)
    recorded, successes = [], 0
    try:
        for seed, chunk in zip(seeds, actions, strict=True):
            obs, _ = reset_episode(env, seed)
            frames = deque([flat_obs(obs)] * obs_horizon, maxlen=obs_horizon)
            states, forces, success = [], [], False
            for step, action in enumerate(chunk):
                if step % act_horizon == 0:
                    states.append(np.stack(frames))
                    forces.append(finger_forces(env))
                obs, _, terminated, truncated, info = env.step(action)
                frames.append(flat_obs(obs))
                success = success or bool(np.asarray(info["success"]).any())
                if bool(np.asarray(terminated).any() or np.asarray(truncated).any()):
                    break
            successes += success
            recorded.append(Episode(seed=seed, state=np.stack(states), force=np.stack(forces)))
    finally:
        env.close()
    info = {
        "task": task,
        "demos": str(demos),
        "demo_request": json.loads((demos / META_FILE).read_text()).get("request"),
        "obs_horizon": obs_horizon,
        "act_horizon": act_horizon,
        "episodes": len(recorded),
        "requests": int(sum(len(e) for e in recorded)),
        "replay_successes": int(successes),
        "how": "demonstration actions replayed open-loop in ManiSkill3 from each episode's seed; "
        "per request the last obs_horizon state observations and finger_forces(env)",
    }
    return recorded, info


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
    from fasa.eval.rollout import request_seed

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


_SERVING = re.compile(r"^serving (ws://[^/\s]+)/", re.MULTILINE)
"""The line `fasa serve` prints once it listens (with --port 0 the only place the port is told)."""


@dataclass
class ServerProcess:
    """A `fasa serve` child process, its log, and the URL it listens on once it has said so."""

    process: subprocess.Popen
    log: Path
    url: str | None = None

    def alive(self) -> bool:
        return self.process.poll() is None

    def tail(self, lines: int = 4) -> str:
        """The log's last non-empty lines, joined by `` | `` (an error stays one line)."""
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join([line.strip() for line in text.splitlines() if line.strip()][-lines:])

    def failure(self, what: str) -> UsageError:
        """``what`` happened, with where the log is and how it ends."""
        return UsageError(f"{what} ({self.log}: {self.tail() or 'empty'})")


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it when its parent dies (Linux), so a killed load test
    leaves no server behind holding the cores of the next one."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _healthy(url: str) -> bool:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(url.replace("ws://", "http://", 1) + "/healthz", timeout=2) as reply:
            return reply.status == 200
    except (OSError, urllib.error.URLError):
        return False


def start_server(
    serve_argv: list[str], log: Path, *, timeout: float = 600.0, env: dict[str, str] | None = None
) -> ServerProcess:
    """Start ``fasa serve SERVE_ARGV`` on a free loopback port (--port 0), its output into ``log``, and
    return once GET /healthz answers 200.

    The port is the one the server prints, not one probed here first, so that two load tests at once
    cannot race for it. A server that exits first, or is not ready within ``timeout`` seconds, is a
    UsageError ending in the log's last lines (the log is kept).
    """
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "fasa", "serve", *serve_argv, "--host", "127.0.0.1", "--port", "0"]
    with open(log, "wb") as handle:
        process = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=handle,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"},
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,  # noqa: PLW1509
        )
    server = ServerProcess(process, log)
    deadline = time.monotonic() + timeout
    try:
        while True:
            if server.url is None:
                found = _SERVING.search(log.read_text(errors="replace"))
                server.url = found.group(1) if found else None
            if server.url is not None and _healthy(server.url):
                return server
            if not server.alive():
                raise server.failure(f"fasa serve exited {process.returncode} before it was ready")
            if time.monotonic() > deadline:
                raise server.failure(f"fasa serve was not ready after {timeout:g} s")
            time.sleep(0.2)
    except BaseException:
        stop_server(server)
        raise


def stop_server(server: ServerProcess, timeout: float = 60.0) -> int:
    """SIGTERM (the server drains its requests and exits 0), SIGKILL after ``timeout`` seconds; the exit code."""
    if server.alive():
        server.process.send_signal(signal.SIGTERM)
        try:
            server.process.wait(timeout)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()
    return server.process.returncode


def summarize_results(folder: Path, budget_ms: float = 200.0) -> dict:
    """The sweep's table: per configuration (a subfolder of ``clients-N.json`` reports) and N, the
    requests per second and latency percentiles, and the most robots served with p95 <= ``budget_ms``,
    no errors and at least 95 % of the paced request rate.

    Writes ``summary.json`` (atomically), ``summary.md`` and, with matplotlib, ``latency_p95.png``.
    """
    import json

    from fasa.io import write_json_atomic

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


__all__ = [
    "Episode",
    "RobotLog",
    "ServerProcess",
    "format_report",
    "load_episodes",
    "record_episodes",
    "run_loadtest",
    "save_episodes",
    "start_server",
    "stop_server",
    "summarize_results",
]
