"""The real-time executor: a robot's control loop that never waits for its policy.

``fasa eval --delay D`` counts a request's delay in control steps, so that a run is deterministic. A real robot has
a clock instead: :class:`AsyncExecutor` sits between its control loop and a :class:`~fasa.runtime.FASARuntime` (or
anything with its ``reset`` / ``act(..., guide=...)``, :class:`fasa.serve.client.RemoteRuntime` over a server),
computes chunks on a background thread and hands out one action per control tick from the chunk that runs now.

The timing, in control ticks of ``period`` seconds (one :meth:`AsyncExecutor.next_action` call per tick):

- A chunk holds the policy's whole window (``guide_horizon`` actions from the step of its request's observation);
  its index i is the action meant for the i-th tick after the request.
- The next request starts at the tick where the running chunk reaches index ``act_horizon``, from that tick's
  observation, as ``fasa eval --delay`` starts it. Its delay D is planned from measured latency: ``D =
  ceil(L / period) + margin``, with L the longest of the last :data:`LATENCY_WINDOW` requests' latencies (from the
  tick that submitted them to the moment their chunk was ready) and ``margin`` the executor's stated allowance for
  jitter (:data:`DEFAULT_MARGIN`), capped at the policy's delay limit ``min(guide_horizon - act_horizon,
  act_horizon)`` (what the running chunk has left past the request, :func:`fasa.request.delay_limit`). A request
  arriving within ceil(L / period) ticks finds the D actions it froze still ahead of or at the running index.
- ``rtc`` (the default): the request carries the running chunk's actions from that index on as a
  :class:`~fasa.request.Guide`: frozen (weight 1) over the first D, which the robot executes while the chunk is
  computed, and pulled toward the previous chunk with RTC's decaying weights over the rest
  (:func:`~fasa.request.rtc_weights`), so the new chunk agrees with what ran meanwhile. ``naive``: no target.
- The new chunk takes over at the first tick after it is ready, from the index of the first action not executed
  since its request: ``k`` when k of the running chunk's actions ran meanwhile (its first k are, under rtc, those
  very actions), so nothing is skipped or run twice.
- The actions left in the running chunk are the action queue. A tick that finds it empty (the chunk ran out before
  the next one came) is a **stall**: the executor returns the robot's hold action (``hold`` passed to
  ``next_action``, or the executor's ``hold`` callable of the last action executed), and counts it. The ticks
  before an episode's first chunk hold as well and are counted apart (``startup_ticks``): a request needs an
  observation, so an episode's first chunk cannot be early.

Nothing in :meth:`~AsyncExecutor.next_action` waits for inference: it reads whether the request in flight is done,
submits the next one to the thread's queue and returns. One request is in flight at most. A failed request raises
its error at the tick that finds it. The thread is a daemon and :meth:`~AsyncExecutor.close` (or the ``with``
block) joins it.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fasa.request import Guide, accepts_guide, rtc_weights

DEFAULT_MARGIN = 1
"""Control ticks the executor plans beyond the measured latency: a request whose chunk comes up to one tick later
than the slowest recent one still finds its frozen actions unexecuted."""

LATENCY_WINDOW = 5
"""Requests whose latency the plan reads (the longest counts): recent enough to follow a machine's load, long enough
that one fast request does not shrink D below the usual."""

EXECUTIONS = ("rtc", "naive")
"""What :class:`AsyncExecutor` runs: RTC's guided chunks, or chunks that only switch at the right index."""


@dataclass
class RequestRecord:
    """One request of an episode: when it ran, what it was planned for and how its chunk met the one before."""

    index: int
    """The request's 0-based index since the episode's reset."""
    tick: int
    """The episode's tick that submitted it (its observation's)."""
    delay: int | None
    """D: the ticks it was planned to take (its frozen actions); None: the episode's first, which freezes nothing."""
    capped: bool = False
    """D was cut to the policy's delay limit (the measured latency asked for more)."""
    latency_ms: float | None = None
    """From submission to the chunk being ready (None: not ready yet)."""
    arrived: int | None = None
    """Ticks from its submission to the tick that first ran its chunk."""
    start: int | None = None
    """The chunk's index its first executed action had: the actions executed meanwhile (``arrived`` less the ticks
    that held at a stall)."""
    steps: int | None = None
    """Denoiser calls behind the chunk."""
    seam_jump: float | None = None
    """``|a - last|`` between the chunk's first executed action and the policy's action executed before it (None:
    the episode's first chunk, which follows holds)."""
    chunk_change: float | None = None
    """The mean ``|a_{j+1} - a_j|`` over the chunk's actions up to the next request: the scale of ``seam_jump``."""

    @property
    def late(self) -> bool:
        """The chunk came after more ticks than D planned (its frozen actions did not cover the wait)."""
        return self.delay is not None and self.arrived is not None and self.arrived > self.delay


@dataclass
class EpisodeStats:
    """What one episode's ticks went through."""

    ticks: int = 0
    stalls: int = 0
    """Ticks after the episode's first chunk that found the queue empty and held."""
    startup_ticks: int = 0
    """Ticks that held for the episode's first chunk."""
    queue_min: int | None = None
    """The fewest actions the queue held at a tick after the first chunk (0 at a stall)."""
    queue_max: int | None = None
    requests: list[RequestRecord] = field(default_factory=list)

    def _queue(self, length: int) -> None:
        self.queue_min = length if self.queue_min is None else min(self.queue_min, length)
        self.queue_max = length if self.queue_max is None else max(self.queue_max, length)


@dataclass
class RunStats:
    """Every episode an executor ran, the one under way last."""

    episodes: list[EpisodeStats] = field(default_factory=list)

    @property
    def stalls(self) -> int:
        return sum(episode.stalls for episode in self.episodes)

    @property
    def ticks(self) -> int:
        return sum(episode.ticks for episode in self.episodes)

    @property
    def requests(self) -> list[RequestRecord]:
        return [request for episode in self.episodes for request in episode.requests]

    @property
    def queue_bounds(self) -> tuple[int | None, int | None]:
        """(fewest, most) actions the queue held at any tick after an episode's first chunk."""
        lows = [e.queue_min for e in self.episodes if e.queue_min is not None]
        highs = [e.queue_max for e in self.episodes if e.queue_max is not None]
        return (min(lows) if lows else None, max(highs) if highs else None)


class _Job:
    """One request on the inference thread: its inputs, and its result or error once ``done`` is set."""

    def __init__(self, work: Callable[[], Any]) -> None:
        self.work = work
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None
        self.submitted = time.perf_counter()
        self.finished: float | None = None

    def run(self) -> None:
        try:
            self.result = self.work()
        except BaseException as error:  # handed to the control loop at the tick that finds it
            self.error = error
        self.finished = time.perf_counter()
        self.done.set()


class AsyncExecutor:
    """Asynchronous chunk execution over a runtime, one action per control tick (see the module).

    ``runtime``: a :class:`~fasa.runtime.FASARuntime` (or one with its ``reset`` and ``act(observation, force,
    generator, guide=...)``) whose policy states ``action_shape`` (its act_horizon) and ``guide_horizon`` (the
    actions a guided chunk may hold). ``period``: the control loop's seconds per tick. ``margin``: ticks planned
    beyond the measured latency. ``delay``: a fixed D instead of the measured one. ``hold``: the robot's hold
    action of the last action executed (``env.hold_action``), where ``next_action`` is not passed one.
    ``generator``: a function of a request's index since reset giving its noise generator (None: the policy's
    own randomness); :meth:`reset` may set another per episode. Bad arguments are one-line UsageErrors.
    """

    def __init__(
        self,
        runtime: Any,
        period: float,
        *,
        margin: int = DEFAULT_MARGIN,
        delay: int | None = None,
        execution: str = "rtc",
        hold: Callable[[np.ndarray | None], np.ndarray] | None = None,
        generator: Callable[[int], Any] | None = None,
        join_timeout: float = 30.0,
    ) -> None:
        from fasa.errors import UsageError

        if isinstance(period, bool) or not isinstance(period, (int, float)) or not period > 0:
            raise UsageError(f"the control period must be > 0 seconds, got {period!r}")
        if isinstance(margin, bool) or not isinstance(margin, int) or margin < 0:
            raise UsageError(f"the margin must be an int >= 0 control ticks, got {margin!r}")
        if execution not in EXECUTIONS:
            raise UsageError(f"the executor runs one of {EXECUTIONS}, got {execution!r}")
        policy = runtime.policy
        name = type(policy).__name__
        if not accepts_guide(getattr(runtime, "act", None)):
            raise UsageError(f"{type(runtime).__name__}.act takes no guide: the executor cannot ask for a window")
        shape, window = getattr(policy, "action_shape", None), getattr(policy, "guide_horizon", None)
        if shape is None or window is None:
            raise UsageError(
                f"{name} states no action_shape and guide_horizon: the executor needs its act_horizon and window"
            )
        self.runtime = runtime
        self.period = float(period)
        self.margin = margin
        self.execution = execution
        self.every = int(shape[0])
        """act_horizon: a chunk's index at which the next request starts."""
        self.window = int(window)
        """guide_horizon: the actions every chunk holds."""
        self.limit = min(self.window - self.every, self.every)
        """The largest D: what a chunk holds past the index where the next request starts."""
        if self.limit < 1:
            raise UsageError(f"{name}'s window of {window} actions leaves none past act_horizon {self.every}")
        if delay is not None and (isinstance(delay, bool) or not isinstance(delay, int) or not delay >= 1):
            raise UsageError(f"a fixed delay must be an int >= 1 control ticks, got {delay!r}")
        if delay is not None and delay > self.limit:
            raise UsageError(f"a fixed delay of {delay} exceeds {name}'s limit {self.limit}")
        self.fixed_delay = delay
        self.hold = hold
        self.generator = generator
        self.join_timeout = join_timeout
        self.latencies_ms: list[float] = []
        """Every request's latency since the executor started (the plan reads the last LATENCY_WINDOW)."""
        self.stats = RunStats()
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name="fasa-executor", daemon=True)
        self._closed = False
        self._thread.start()
        self._episode_state()

    # -- the inference thread -----------------------------------------------------------
    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            job.run()

    def _submit(self, work: Callable[[], Any]) -> _Job:
        if self._closed:
            raise RuntimeError("the executor is closed")
        job = _Job(work)
        self._jobs.put(job)
        return job

    # -- the plan -----------------------------------------------------------------------
    def planned_delay(self) -> tuple[int, bool]:
        """(D for the next request, whether the cap cut it): the fixed delay, or ceil(L / period) + margin from the
        longest latency L of the last LATENCY_WINDOW requests, capped at the limit (1 + margin before any)."""
        if self.fixed_delay is not None:
            return self.fixed_delay, False
        recent = self.latencies_ms[-LATENCY_WINDOW:]
        ticks = math.ceil(max(recent) / 1e3 / self.period) if recent else 1
        wanted = max(ticks, 1) + self.margin
        return min(wanted, self.limit), wanted > self.limit

    def warm_up(self, observation: Any, force: np.ndarray | None = None, requests: int = 2) -> float:
        """Run ``requests`` whole-window requests on the inference thread, waiting for each (before an episode: a
        traced or exported denoiser's first calls build its kernels), then reset the runtime. The last one's
        latency seeds the plan, so that an episode's first D reads a warm request; returns it in milliseconds."""
        if self._flight is not None:
            raise RuntimeError("warm_up with a request in flight: call it before an episode or after reset")
        runtime, guide = self.runtime, Guide(self.window)
        latency = math.nan
        for _ in range(requests):
            job = self._submit(lambda: runtime.act(observation, force=force, guide=guide))
            if not job.done.wait(self.join_timeout):
                raise RuntimeError(f"a warm-up request did not finish within {self.join_timeout:g} s")
            if job.error is not None:
                raise job.error
            latency = (job.finished - job.submitted) * 1e3
        runtime.reset()
        if requests:
            self.latencies_ms.append(latency)
        return latency

    # -- the control loop's side --------------------------------------------------------
    def _episode_state(self) -> None:
        self.episode = EpisodeStats()
        self.stats.episodes.append(self.episode)
        self._chunk: np.ndarray | None = None
        self._position = 0
        """The running chunk's index of the next action to execute."""
        self._flight: tuple[_Job, RequestRecord] | None = None
        self._meanwhile = 0
        """Actions executed since the request in flight was submitted."""
        self._last: np.ndarray | None = None
        """The action executed last (a hold included): what the hold action keeps."""
        self._last_policy: np.ndarray | None = None
        self._requests = 0

    def reset(self, generator: Callable[[int], Any] | None = None) -> None:
        """Start an episode: waits for a request still in flight (its chunk is dropped, at most one latency), then
        resets the runtime; ``generator``: this episode's (None: the one the executor has)."""
        if self._flight is not None and not self._flight[0].done.wait(self.join_timeout):
            raise RuntimeError(f"the request in flight did not finish within {self.join_timeout:g} s of reset")
        if generator is not None:
            self.generator = generator
        self.runtime.reset()
        if self.episode.ticks or self.episode.requests:
            self._episode_state()
        else:  # nothing ran since the last reset: the same (empty) episode
            self._chunk, self._flight, self._position, self._meanwhile = None, None, 0, 0
            self._last = self._last_policy = None
            self._requests = 0

    def next_action(self, observation: Any, force: np.ndarray | None = None, hold: np.ndarray | None = None) -> Any:
        """The action for this tick, at once: from the running chunk, or the hold action at a stall or before the
        episode's first chunk (``hold``; None: the executor's ``hold`` callable of the last action executed).

        ``observation`` (and ``force``) is this tick's, the policy's input as ``FASARuntime.act`` takes it; a request
        submitted at this tick reads it on the inference thread, so the caller must not change it afterwards.
        """
        if self._closed:
            raise RuntimeError("the executor is closed")
        episode = self.episode
        tick = episode.ticks
        episode.ticks += 1
        self._take_arrival()
        if self._chunk is None and self._flight is None:  # the episode's first request
            self._request(observation, force, tick, None)
        if self._chunk is not None and self._flight is None and self._position >= self.every:
            self._request(observation, force, tick, self._chunk[self._position :])
        if self._chunk is None:
            episode.startup_ticks += 1
            return self._held(hold)
        available = len(self._chunk) - self._position
        episode._queue(available)
        if available <= 0:
            episode.stalls += 1
            return self._held(hold)
        action = self._chunk[self._position]
        self._position += 1
        self._meanwhile += 1
        self._last = self._last_policy = action
        return action

    def _held(self, hold: np.ndarray | None) -> np.ndarray:
        from fasa.errors import UsageError

        if hold is None:
            if self.hold is None:
                raise UsageError(
                    "the queue is empty and no hold action is known: pass hold= to next_action or the executor"
                )
            hold = self.hold(self._last)
        self._last = hold
        return hold

    def _request(self, observation: Any, force: np.ndarray | None, tick: int, target: np.ndarray | None) -> None:
        """Submit the next request from this tick's observation, guided by ``target`` (the running chunk's actions
        from this tick on; None: the episode's first request)."""
        index = self._requests
        self._requests += 1
        if target is None:
            delay, capped, guide = None, False, Guide(self.window)
        else:
            delay, capped = self.planned_delay()
            if self.execution == "rtc":
                overlap = min(len(target), self.window)
                weights = rtc_weights(overlap, min(delay, overlap))
                guide = Guide(self.window, np.array(target[:overlap]), weights)
            else:
                guide = Guide(self.window)
        generator = self.generator(index) if self.generator is not None else None
        runtime = self.runtime

        def work() -> Any:
            return runtime.act(observation, force=force, generator=generator, guide=guide)

        record = RequestRecord(index=index, tick=tick, delay=delay, capped=capped)
        self.episode.requests.append(record)
        self._flight = (self._submit(work), record)
        self._meanwhile = 0

    def _take_arrival(self) -> None:
        """Switch to the chunk in flight if it is ready (raise its error if it failed)."""
        if self._flight is None or not self._flight[0].done.is_set():
            return
        job, record = self._flight
        self._flight = None
        record.latency_ms = (job.finished - job.submitted) * 1e3
        self.latencies_ms.append(record.latency_ms)
        if job.error is not None:
            raise job.error
        result = job.result
        chunk = np.asarray(result.actions)
        start = min(self._meanwhile, len(chunk))
        record.arrived = self.episode.ticks - 1 - record.tick  # this tick's index, less the submitting one's
        record.start, record.steps = start, getattr(result, "steps", None)
        run = chunk[start : max(self.every, start + 1)]
        if len(run) > 1:
            record.chunk_change = float(np.mean(np.linalg.norm(np.diff(run, axis=0), axis=1)))
        if self._last_policy is not None and start < len(chunk):
            record.seam_jump = float(np.linalg.norm(np.asarray(chunk[start]) - np.asarray(self._last_policy)))
        self._chunk, self._position = chunk, start

    # -- shutdown -----------------------------------------------------------------------
    @property
    def alive(self) -> bool:
        """Whether the inference thread runs."""
        return self._thread.is_alive()

    def close(self) -> None:
        """Stop the inference thread after the request in flight and join it (at most ``join_timeout`` seconds)."""
        if not self._closed:
            self._closed = True
            self._jobs.put(None)
        self._thread.join(self.join_timeout)
        if self._thread.is_alive():
            raise RuntimeError(f"the executor's inference thread still runs {self.join_timeout:g} s after close")

    def __enter__(self) -> AsyncExecutor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class Ticker:
    """A control clock of ``period`` seconds: :meth:`wait` sleeps to the next tick's start and counts the ticks the
    loop's own work overran (the robot's side, not inference: the executor never waits)."""

    def __init__(self, period: float, clock: Callable[[], float] = time.perf_counter) -> None:
        self.period, self.clock = float(period), clock
        self.next = clock()
        self.overruns = 0
        """Ticks whose start had already passed when the loop asked for them."""

    def wait(self) -> None:
        self.next += self.period
        now = self.clock()
        if now < self.next:
            time.sleep(self.next - now)
        else:
            self.overruns += 1
            self.next = now  # start again from now: a late loop does not rush to catch up


def control_loop(
    executor: AsyncExecutor,
    observe: Callable[[], tuple[Any, np.ndarray | None]],
    apply: Callable[[Any], bool],
    *,
    max_ticks: int | None = None,
    ticker: Ticker | None = None,
) -> EpisodeStats:
    """One episode at the executor's period: each tick ``observe()`` gives (observation, force), the executor the
    action and ``apply(action)`` whether the episode is over; until then or ``max_ticks``. The caller resets the
    robot and the executor first. Returns the episode's stats (``ticker.overruns`` counts late ticks)."""
    ticker = ticker if ticker is not None else Ticker(executor.period)
    ticker.next = ticker.clock()
    ticks = 0
    while max_ticks is None or ticks < max_ticks:
        observation, force = observe()
        done = apply(executor.next_action(observation, force))
        ticks += 1
        if done:
            break
        ticker.wait()
    return executor.episode


__all__ = [
    "DEFAULT_MARGIN",
    "EXECUTIONS",
    "LATENCY_WINDOW",
    "AsyncExecutor",
    "EpisodeStats",
    "RequestRecord",
    "RunStats",
    "Ticker",
    "control_loop",
]
