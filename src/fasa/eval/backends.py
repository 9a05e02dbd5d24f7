"""Where episodes run: a local process pool, or Ray tasks on a cluster, behind one interface.

A backend is a context manager whose ``run(jobs)`` yields one episode line per job (a job is
one (mode, episode) pair, :func:`fasa.eval.runner.run_job`), each as soon as it is finished;
:func:`fasa.eval.evaluate.evaluate` appends every line to ``episodes.jsonl`` at once. Every
worker holds one env and one policy (:class:`~fasa.eval.runner.WorkerSetup`) and an episode
is a function of its job, so the backends give the same lines in any order, and a run started
on one resumes on the other.

* ``process``: :class:`~fasa.eval.runner.EpisodePool`, ``workers`` spawned processes (or this
  one), lines in job order.
* ``ray``: :class:`RayBackend`, ``workers`` Ray actors of ``threads`` CPUs each, on the
  cluster at ``address`` (``ray start --head`` prints it) or on a local Ray instance, lines in
  the order they finish. The policy's files travel with the actors, so a node needs fasa and
  its simulator installed (the same versions as here), not the checkpoint.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterator
from pathlib import Path

from fasa.errors import UsageError
from fasa.eval.runner import EpisodePool, WorkerSetup

BACKENDS = ("process", "ray")


def policy_files(folder: str | Path) -> dict[str, bytes]:
    """The checkpoint folder's files (config.json, model.safetensors, ...), to rebuild it on another machine."""
    return {path.name: path.read_bytes() for path in sorted(Path(folder).iterdir()) if path.is_file()}


class _EpisodeActor:
    """One Ray worker: the policy (rebuilt from its files) and the env of a WorkerSetup, held for every job."""

    def __init__(self, setup: WorkerSetup, files: dict[str, bytes]) -> None:
        import dataclasses
        import tempfile

        from fasa.eval.runner import init_worker

        folder = Path(tempfile.mkdtemp(prefix="fasa-policy-"))
        for name, data in files.items():
            (folder / name).write_bytes(data)
        init_worker(dataclasses.replace(setup, policy=str(folder)))

    def run(self, job: dict) -> dict:
        from fasa.eval.runner import run_job

        return run_job(job)

    def ready(self) -> bool:
        return True


class RayBackend:
    """Runs jobs on ``workers`` Ray actors; ``run`` yields the lines as they finish.

    Connects to the Ray cluster at ``address`` (``"auto"``: the one this machine belongs to),
    else starts a local instance with ``workers * threads`` CPUs; an instance already running
    in this process (``ray.init`` called before) is used as it is and left running.
    """

    def __init__(self, setup: WorkerSetup, workers: int, address: str | None = None) -> None:
        self.setup, self.workers, self.address = setup, workers, address
        self._started = False
        self._actors: list = []

    def __enter__(self) -> RayBackend:
        try:
            import ray
        except ImportError:
            raise UsageError("--backend ray needs Ray: pip install 'fasa[ray]'") from None
        if not ray.is_initialized():
            if self.address:
                ray.init(address=self.address, log_to_driver=False)
            else:
                ray.init(num_cpus=self.workers * self.setup.threads, include_dashboard=False, log_to_driver=False)
            self._started = True
        actor = ray.remote(num_cpus=self.setup.threads)(_EpisodeActor)
        files = ray.put(policy_files(self.setup.policy))
        self._actors = [actor.remote(self.setup, files) for _ in range(self.workers)]
        ray.get([a.ready.remote() for a in self._actors])  # a broken worker fails here, before any job
        return self

    def run(self, jobs: list[dict]) -> Iterator[dict]:
        """The episode lines, each as soon as its actor finishes it (one job per actor at a time)."""
        import ray

        waiting = deque(jobs)
        running: dict = {}
        for actor in self._actors:
            if waiting:
                running[actor.run.remote(waiting.popleft())] = actor
        while running:
            [done], _ = ray.wait(list(running), num_returns=1)
            actor = running.pop(done)
            if waiting:
                running[actor.run.remote(waiting.popleft())] = actor
            yield ray.get(done)

    def __exit__(self, *exc) -> None:
        import ray

        for actor in self._actors:
            ray.kill(actor)
        self._actors = []
        if self._started:
            ray.shutdown()


def make_backend(name: str, setup: WorkerSetup, workers: int, address: str | None = None):
    """The backend ``name`` (process or ray) for ``workers`` workers of ``setup``."""
    if name == "process":
        if address is not None:
            raise UsageError("--address is for --backend ray")
        return EpisodePool(setup, workers)
    if name == "ray":
        return RayBackend(setup, workers, address or os.environ.get("RAY_ADDRESS") or None)
    raise UsageError(f"--backend must be one of {BACKENDS}, got {name!r}")


__all__ = ["BACKENDS", "RayBackend", "make_backend", "policy_files"]
