"""Running episodes: one policy and one env (an :class:`~fasa.envs.base.EnvAdapter`) per worker
process, jobs handed out in order.

A job is one (mode, episode) pair; its result is one line of episodes.jsonl. With one
worker the jobs run in this process; with more, in a pool of spawned processes, each
loading the policy and building its env once.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

from fasa.config import FASAConfig
from fasa.results_io import recorded_engine

ROUNDED_KEYS = (
    "latency_ms",
    "controller_us",
    "encode_ms",
    "s_min",
    "s_max",
    "motion_index",
    "delta_vision",
    "delta_force",
    "force_norm",
    "seam_jump",
    "chunk_change",
)
"""Per-request float lists stored with 4 decimals (NaN as null): the files stay small and readable."""


@dataclass(frozen=True)
class WorkerSetup:
    policy: str
    sampler: str
    base_steps: int
    task: str
    threads: int
    trace: bool
    policy_format: str = "fasa"
    """A name in fasa.policies.formats (fasa, lerobot, python)."""
    engine: str | None = None
    """The denoiser's engine (fasa.sampling.engines); None: traced or eager as ``trace`` says."""
    device: str = "cpu"
    """Where torch samples (cpu or cuda)."""
    max_episode_steps: int | None = None
    """None: the task's own horizon."""
    server: str | None = None
    """A running `fasa serve` that answers every request (its URL); the policy is then not loaded here."""
    api_key: str | None = None
    """Sent to ``server`` as ``Authorization: Api-Key KEY``."""
    server_timeout: float = 60.0
    """Seconds a worker waits for one reply of ``server``; then fasa.serve.client.ServerTimeout (one line)."""


def worker_setup(args: Any, run: dict) -> WorkerSetup:
    """What every worker of an eval-like run (``fasa eval``, ``fasa tune``) loads: ``args`` is the run's
    EvalArgs, ``run`` its run.json, whose recorded engine wins so that a resumed run keeps its engine."""
    engine = recorded_engine(run, "eager")  # runs from before the option ran eagerly
    return WorkerSetup(
        policy=str(args.policy_dir),
        sampler=args.sampler,
        base_steps=args.base_steps,
        task=args.task,
        threads=args.threads,
        trace=engine == "traced",
        engine=engine,
        device=args.device,
        policy_format=args.policy_format,
        max_episode_steps=args.max_episode_steps,
        server=args.server,
        api_key=args.api_key,
        server_timeout=args.server_timeout,
    )


_WORKER: dict = {}


def init_worker(setup: WorkerSetup) -> None:
    import torch

    import fasa.adapters.lerobot_format  # noqa: F401  (registers --policy-format lerobot in a spawned worker)
    from fasa.envs.registry import make_adapter
    from fasa.policies.formats import policy_format, prepare_engine
    from fasa.runtime import policy_option

    torch.set_num_threads(setup.threads)
    if setup.server is not None:
        _init_remote_worker(setup)
        return
    _WORKER.pop("remote", None)
    entry = policy_format(setup.policy_format)
    loaded = entry.load(setup.policy, setup.sampler, setup.base_steps)
    if entry.run_episode is not None:  # a policy in its own episode loop (LeRobot's, with its processors)
        if setup.engine not in (None, "eager"):
            prepare_engine(loaded, setup.engine, setup.device, setup.policy)
        env = make_adapter(setup.task, obs_mode="state", max_episode_steps=setup.max_episode_steps)
        _WORKER.update(policy=None, foreign=(entry.run_episode, loaded), env=env)
        return
    _WORKER.pop("foreign", None)
    policy = loaded
    if setup.engine is not None or setup.device != "cpu":
        prepare_engine(policy, setup.engine or ("traced" if setup.trace else "eager"), setup.device, setup.policy)
    elif setup.trace:
        policy.trace_for_inference()
    tasks = policy_option(policy, "onehot_tasks")
    options = {"onehot_tasks": tasks} if tasks else {}  # a multi-task policy's condition
    images = policy_option(policy, "uses_images")
    env = make_adapter(
        setup.task,
        obs_mode="rgb" if images else "state",
        image_size=policy_option(policy, "image_size") if images else None,
        max_episode_steps=setup.max_episode_steps,
        **options,
    )
    _WORKER.update(policy=policy, env=env)


def _init_remote_worker(setup: WorkerSetup) -> None:
    """A worker whose requests go to a running `fasa serve`: one connection, the env built from its metadata."""
    from fasa.envs.registry import make_adapter
    from fasa.serve.client import RemoteRuntime

    client = remote_client(setup)
    meta = client.get_server_metadata()
    rgb = meta["observation"].get("rgb")
    options = {"onehot_tasks": tuple(meta["tasks"])} if meta.get("tasks") else {}  # a multi-task policy's one-hot
    env = make_adapter(
        setup.task,
        obs_mode="rgb" if rgb else "state",
        image_size=rgb["shape"][1] if rgb else None,
        max_episode_steps=setup.max_episode_steps,
        **options,
    )
    _WORKER.pop("foreign", None)
    _WORKER.update(policy=None, remote=RemoteRuntime(client), engine=meta.get("engine", "eager"), env=env)


def remote_client(setup: WorkerSetup) -> Any:
    """A worker's connection to ``setup.server``: a reply not there within ``setup.server_timeout`` raises
    ServerTimeout (a stalled server would otherwise hold every worker for ever)."""
    from fasa.serve.client import WebsocketClientPolicy

    return WebsocketClientPolicy(setup.server, api_key=setup.api_key, timeout=setup.server_timeout)


def _round_floats(values: list, digits: int = 4) -> list:
    return [None if v is None or (isinstance(v, float) and math.isnan(v)) else round(v, digits) for v in values]


def run_job(job: dict) -> dict:
    """One episode of one mode: ``job`` has mode, episode, seed, config (a FASAConfig dict), static_steps, and
    where they are not the neutral 0 and sync, delay and execution (:mod:`fasa.request`)."""
    from fasa.errors import UsageError
    from fasa.eval.rollout import run_episode
    from fasa.request import NEUTRAL
    from fasa.runtime import FASARuntime, policy_option

    policy = _WORKER["policy"]
    config = FASAConfig.from_dict(job["config"])
    timing = {key: job.get(key, value) for key, value in NEUTRAL.items()}
    remote = _WORKER.get("remote")
    if remote is not None:  # every request through the server; the same seeds as in-process
        remote.replies.clear()
        record = run_episode(remote, _WORKER["env"], job["seed"], use_force=config.w_force > 0, **timing)
    elif _WORKER.get("foreign") is not None:  # the format's own episode loop (fasa.policies.formats)
        if timing != NEUTRAL:
            raise UsageError("--delay/--execution: a policy in its own episode loop (LeRobot's) runs synchronously")
        episode, loaded = _WORKER["foreign"]
        record = episode(loaded, config, _WORKER["env"], job["seed"], use_force=config.w_force > 0)
    else:
        runtime = FASARuntime(policy, config)
        record = run_episode(runtime, _WORKER["env"], job["seed"], use_force=config.w_force > 0, **timing)
    line = {"mode": job["mode"], "episode": job["episode"], **asdict(record)}
    line["static_steps"] = job.get("static_steps")
    if policy is not None:
        line["engine"] = policy_option(policy, "engine")
    else:  # a foreign loop's setup may say what computes its calls (LeRobot's: its use_engine)
        line["engine"] = getattr((_WORKER.get("foreign") or (None, None))[1], "engine", None) or "eager"
    line["traced"] = line["engine"] == "traced"
    choices = getattr(policy, "engine_choices", None) if policy is not None else None
    if choices:  # auto: which engine each batch size ran on, as measured in this worker
        line["engine_choices"] = {str(bucket): name for bucket, name in sorted(choices.items())}
    if remote is not None:  # latency_ms is the round trip; the server's own times beside it
        line["engine"] = _WORKER["engine"]
        line["traced"] = line["engine"] == "traced"
        for key in ("infer_ms", "queue_ms"):
            line[f"server_{key}"] = _round_floats([reply["server_timing"][key] for reply in remote.replies])
    for key in ROUNDED_KEYS:
        line[key] = _round_floats(line[key])
    return line


class EpisodePool:
    """Runs jobs in order on ``workers`` processes (or in this one); use as a context manager."""

    def __init__(self, setup: WorkerSetup, workers: int) -> None:
        self.setup, self.workers, self._pool = setup, workers, None

    def __enter__(self) -> EpisodePool:
        if self.workers > 1:
            import multiprocessing as mp

            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=init_worker, initargs=(self.setup,))
        else:
            init_worker(self.setup)
        return self

    def run(self, jobs: list[dict]) -> Iterator[dict]:
        """The episode lines, in the order of ``jobs``."""
        return self._pool.imap(run_job, jobs) if self._pool is not None else map(run_job, jobs)

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()


__all__ = ["EpisodePool", "WorkerSetup", "init_worker", "remote_client", "run_job"]
