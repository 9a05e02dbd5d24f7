"""The continuous batcher on a thread of its own: :class:`BatchWorker` owns a
:class:`~fasa.serve.batching.ContinuousBatch` and takes the server's jobs through a queue, each answered
through a future with its sample and timing (or the error that failed it)."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from fasa.serve.kernels import Lane


class LaneBatch(Protocol):
    """What the worker drives: :class:`~fasa.serve.batching.ContinuousBatch`'s lanes, admission and iteration
    (named here, so that the worker needs the batcher's interface, not its module)."""

    lanes: list[Lane]

    @property
    def room(self) -> int | None:
        """How many more lanes may join now (None: no limit)."""

    def add(
        self, condition: Any, num_steps: int, generator: torch.Generator | None = None, tag: Any = None, **known: Any
    ) -> Lane:
        """Start a sample that joins at the next iteration (``known``: its ``prefix`` and ``mask`` to inpaint)."""

    def drop_cancelled(self) -> list[Lane]:
        """Remove the lanes marked cancelled; returns them."""

    def iterate(self) -> list[Lane]:
        """One batched denoiser call over the lanes; returns those that finished."""


@dataclass
class SampleRequest:
    """What a job's ``prepare`` returns: the sample to denoise."""

    condition: Any
    num_steps: int
    generator: torch.Generator | None = None
    prefix: torch.Tensor | None = None
    """The known part to inpaint, in the sample's units (None: none; see ContinuousBatch.add)."""
    mask: torch.Tensor | None = None
    """Its weights per index."""


@dataclass
class SampleResult:
    """A finished job: the denoised sample and what it went through."""

    sample: torch.Tensor | None
    """None: the job's ``prepare`` did the whole work itself (it returned no SampleRequest)."""
    context: Any
    """Whatever ``prepare`` returned beside the SampleRequest."""
    queue_ms: float
    """From submit to the start of ``prepare`` (waiting for room in the batch)."""
    prepare_ms: float
    denoise_ms: float
    """From joining the batch to leaving it."""
    batch_sizes: list[int]


@dataclass(eq=False)
class Job:
    prepare: Callable[[], tuple[SampleRequest, Any]]
    future: Future
    submitted: float
    lane: Lane | None = None
    abandoned: bool = False
    timing: tuple = ()
    """(prepare started, prepare ended, context), set on admission."""

    def abandon(self) -> None:
        """The caller no longer wants the result: the sample leaves the batch at the next iteration."""
        self.abandoned = True
        if self.lane is not None:
            self.lane.cancelled = True
        self.future.cancel()


class Abandoned(Exception):
    """The job was abandoned before it finished."""


class BatchWorker:
    """Runs a :class:`ContinuousBatch` on its own thread; jobs arrive through :meth:`submit`.

    A job's ``prepare`` (the policy's encoder and the FASA controller, in the server) runs on
    the worker thread when the job is admitted, so that all torch work stays on one thread. Jobs
    are admitted in arrival order while the batch has room, before every iteration: a job that
    arrives while others are being denoised joins at the next denoiser call. A ``prepare`` that
    returns ``(None, context)`` did all its work itself (a request the batch cannot denoise, run
    whole between two iterations): its job is done with no sample.
    """

    def __init__(self, batch: LaneBatch, name: str = "fasa-batcher") -> None:
        self.batch = batch
        self._queue: queue.Queue[Job | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._stopping = False
        self._thread.start()

    def submit(self, prepare: Callable[[], tuple[SampleRequest, Any]]) -> Job:
        """Queue a job; its ``future`` gets a :class:`SampleResult` or the exception ``prepare`` or the batch raised."""
        if self._stopping:
            raise RuntimeError("the batch worker is stopped")
        job = Job(prepare=prepare, future=Future(), submitted=time.perf_counter())
        self._queue.put(job)
        return job

    def pending(self) -> int:
        """Jobs waiting to be admitted."""
        return self._queue.qsize()

    @property
    def alive(self) -> bool:
        """Whether the worker takes jobs: its thread runs and it was not closed (a health check reads it)."""
        return self._thread.is_alive() and not self._stopping

    def close(self, timeout: float = 10.0) -> None:
        """Stop after the samples in flight; jobs still queued fail."""
        self._stopping = True
        self._queue.put(None)
        self._thread.join(timeout)

    def _admit(self, job: Job) -> None:
        if job.abandoned or not job.future.set_running_or_notify_cancel():
            return
        started = time.perf_counter()
        try:
            request, context = job.prepare()
            prepared = time.perf_counter()
            if request is None:  # done in prepare: no lane
                queue_ms, prepare_ms = (started - job.submitted) * 1e3, (prepared - started) * 1e3
                job.future.set_result(SampleResult(None, context, queue_ms, prepare_ms, 0.0, []))
                return
            guided = request.prefix is not None or request.mask is not None
            known = {"prefix": request.prefix, "mask": request.mask} if guided else {}
            job.lane = self.batch.add(request.condition, request.num_steps, request.generator, tag=job, **known)
        except BaseException as error:  # a bad request fails alone; the batch goes on
            job.future.set_exception(error)
            return
        job.lane.cancelled = job.abandoned
        job.timing = (started, prepared, context)

    def _run(self) -> None:
        stop = False
        while True:
            # admit: block for work when nothing is in flight, otherwise take only what is already queued
            while not stop and (self.batch.room is None or self.batch.room > 0):
                try:
                    job = self._queue.get(block=not self.batch.lanes)
                except queue.Empty:
                    break
                if job is None:
                    stop = True
                    break
                self._admit(job)
            for lane in self.batch.drop_cancelled():
                if not lane.tag.future.done():
                    lane.tag.future.set_exception(Abandoned())
            if not self.batch.lanes:
                if stop:
                    break
                continue
            try:
                finished = self.batch.iterate()
            except BaseException as error:  # the denoiser failed: every sample in the batch fails with it
                for lane in self.batch.lanes:
                    if not lane.tag.future.done():
                        lane.tag.future.set_exception(error)
                self.batch.lanes = []
                continue
            now = time.perf_counter()
            for lane in finished:
                job: Job = lane.tag
                started, prepared, context = job.timing
                if job.future.done():
                    continue
                job.future.set_result(
                    SampleResult(
                        sample=lane.sample,
                        context=context,
                        queue_ms=(started - job.submitted) * 1e3,
                        prepare_ms=(prepared - started) * 1e3,
                        denoise_ms=(now - prepared) * 1e3,
                        batch_sizes=lane.batch_sizes,
                    )
                )
        # stopped: whatever is still queued fails
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            if job is not None and job.future.set_running_or_notify_cancel():
                job.future.set_exception(RuntimeError("the batch worker stopped"))


__all__ = ["Abandoned", "BatchWorker", "Job", "LaneBatch", "SampleRequest", "SampleResult"]
