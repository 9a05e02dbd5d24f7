"""The real-time executor (fasa.executor) at wall-clock rate with a fake policy that sleeps for its latency: stalls
when inference is slower than the queue, none when it is not, D from measured latency and the stated margin, the
seam under rtc, and a thread that always stops."""

import math
import threading
import time

import numpy as np
import pytest

from fasa import FASAConfig, FASARuntime
from fasa.errors import UsageError
from fasa.executor import LATENCY_WINDOW, AsyncExecutor, Ticker, control_loop
from fasa.policy_protocol import Encoding

HOLD = -1.0


class Sleepy:
    """A policy that takes ``latency`` seconds per chunk; action i of request r is (100 r + i, the tick of its
    observation); under a guide it keeps the target where the weight is 1, as inpainting promises."""

    base_steps = 4
    obs_horizon = 1

    def __init__(self, latency, act_horizon=4, window=8, fail_at=None):
        self.latency, self.action_shape, self.guide_horizon = latency, (act_horizon, 2), window
        self.requests, self.guides, self.seen, self.fail_at = 0, [], [], fail_at

    def encode(self, observation):
        self.seen.append(float(np.asarray(observation).reshape(-1)[0]))
        return Encoding(condition=None, qpos=np.zeros(2), qvel=np.zeros(2))

    def generate(self, encoding, num_steps, generator=None, guide=None):
        time.sleep(self.latency)
        if self.requests == self.fail_at:
            raise ValueError("the policy broke")
        length = self.action_shape[0] if guide is None else guide.length
        chunk = np.array([[100 * self.requests + i, self.seen[-1]] for i in range(length)], dtype=float)
        self.requests += 1
        self.guides.append(guide)
        if guide is not None and guide.target is not None:
            hard = np.asarray(guide.weights) >= 1
            chunk[: len(hard)][hard] = guide.target[hard]
        return chunk


def _executor(policy, period, **options):
    runtime = FASARuntime(policy, FASAConfig(base_steps=4))
    return AsyncExecutor(runtime, period, hold=lambda last: np.array([HOLD, 0.0]), **options)


def _run(executor, ticks):
    """An episode of ``ticks`` ticks at the executor's period; the robot's state is the tick count. Returns the
    actions executed."""
    executed = []

    def observe():
        return np.full((1, 1), float(len(executed)), dtype=np.float32), None

    def apply(action):
        executed.append(np.array(action))
        return False

    executor.reset()
    control_loop(executor, observe, apply, max_ticks=ticks)
    return executed


def _expected_delay(executor, request_index, latencies):
    recent = latencies[max(0, request_index - LATENCY_WINDOW) : request_index]
    wanted = max(math.ceil(max(recent) / 1e3 / executor.period), 1) + executor.margin
    return min(wanted, executor.limit), wanted > executor.limit


def test_fast_inference_never_stalls_and_rtc_runs_each_chunk_on_from_what_ran():
    policy = Sleepy(latency=0.005)
    with _executor(policy, period=0.04) as executor:
        executed = _run(executor, 30)
        episode = executor.episode
    assert episode.ticks == 30 and episode.stalls == 0 and 1 <= episode.startup_ticks <= 2
    low, high = executor.stats.queue_bounds
    assert low >= 1 and high <= policy.guide_horizon  # the queue never ran dry, never held more than a window
    later = episode.requests[1:]
    assert later and all(r.delay == 2 and not r.capped for r in later)  # ceil(5 ms / 40 ms) = 1, + margin 1
    for record in [r for r in later if r.arrived is not None]:  # the last may still be in flight
        assert not record.late and record.start == record.arrived <= record.delay
        assert record.seam_jump == 1.0  # the frozen action after the last one that ran: the chunk's own step
    labels = [a[0] for a in executed if a[0] != HOLD]
    assert len(labels) == len(set(labels))  # nothing skipped twice or run twice
    # each request started at index act_horizon of the chunk before, from the tick of its observation
    assert [r.tick for r in episode.requests[1:3]] == [episode.startup_ticks + 4, episode.startup_ticks + 8]


def test_inference_slower_than_the_queue_stalls_and_the_stalls_are_counted():
    policy = Sleepy(latency=0.12)
    with _executor(policy, period=0.01) as executor:
        executed = _run(executor, 60)
        episode = executor.episode
    holds = sum(a[0] == HOLD for a in executed)
    assert episode.stalls > 0 and holds == episode.stalls + episode.startup_ticks
    assert episode.queue_min == 0
    assert all(r.capped and r.delay == executor.limit for r in episode.requests[1:] if r.delay is not None)
    assert any(r.late for r in episode.requests)


@pytest.mark.parametrize("margin", [0, 2])
def test_the_delay_is_the_measured_latency_in_ticks_plus_the_margin(margin):
    policy = Sleepy(latency=0.03, act_horizon=6, window=14)  # limit 6
    with _executor(policy, period=0.02, margin=margin) as executor:
        _run(executor, 40)
        records = executor.episode.requests
        latencies = executor.latencies_ms
    assert executor.margin == margin and len(records) >= 3
    for record in records[1:]:  # one request in flight at most: the ones before it had all arrived
        assert (record.delay, record.capped) == _expected_delay(executor, record.index, latencies)
    # the guide froze exactly D actions of the chunk that ran
    for record, guide in zip(records[1:], policy.guides[1:], strict=False):
        assert int(np.sum(np.asarray(guide.weights) == 1.0)) == record.delay


def test_a_fixed_delay_and_naive_execution():
    policy = Sleepy(latency=0.005)
    with _executor(policy, period=0.03, delay=3, execution="naive") as executor:
        _run(executor, 20)
    assert all(r.delay == 3 for r in executor.episode.requests[1:])
    assert all(g.target is None and g.length == 8 for g in policy.guides)


def test_close_stops_the_thread_even_with_a_request_in_flight():
    policy = Sleepy(latency=0.2)
    executor = _executor(policy, period=0.01)
    executor.reset()
    executor.next_action(np.zeros((1, 1), np.float32))  # the first request is now in flight
    executor.close()
    assert not executor.alive
    assert not any(t.name == "fasa-executor" and t.is_alive() for t in threading.enumerate())
    with pytest.raises(RuntimeError, match="closed"):
        executor.next_action(np.zeros((1, 1), np.float32))
    executor.close()  # twice is fine


def test_reset_drops_the_request_in_flight_and_starts_a_new_episode():
    policy = Sleepy(latency=0.05)
    with _executor(policy, period=0.01) as executor:
        executor.next_action(np.zeros((1, 1), np.float32))
        executor.reset()
        assert len(executor.stats.episodes) == 2 and executor.episode.ticks == 0
        _run(executor, 10)
        assert executor.episode.requests[0].index == 0


def test_a_failed_request_raises_at_the_tick_that_finds_it():
    policy = Sleepy(latency=0.0, fail_at=0)
    with _executor(policy, period=0.01) as executor:
        executor.next_action(np.zeros((1, 1), np.float32))
        time.sleep(0.05)
        with pytest.raises(ValueError, match="the policy broke"):
            executor.next_action(np.zeros((1, 1), np.float32))


def test_bad_arguments_are_one_line_usage_errors():
    runtime = FASARuntime(Sleepy(0.0), FASAConfig(base_steps=4))
    for options, message in [
        ({"period": 0}, "period must be > 0"),
        ({"period": 0.1, "margin": -1}, "margin must be an int >= 0"),
        ({"period": 0.1, "execution": "sync"}, "runs one of"),
        ({"period": 0.1, "delay": 5}, "exceeds Sleepy's limit 4"),
    ]:
        with pytest.raises(UsageError, match=message):
            AsyncExecutor(runtime, **options)
    plain = Sleepy(0.0)
    plain.guide_horizon = None
    with pytest.raises(UsageError, match="states no action_shape and guide_horizon"):
        AsyncExecutor(FASARuntime(plain, FASAConfig(base_steps=4)), 0.1)
    with AsyncExecutor(runtime, 0.1) as executor, pytest.raises(UsageError, match="no hold action"):
        executor.next_action(np.zeros((1, 1), np.float32))  # startup holds, and none is known
    with AsyncExecutor(runtime, 0.1) as executor:  # a hold passed in is enough
        assert executor.next_action(np.zeros((1, 1), np.float32), hold=np.zeros(2)).tolist() == [0.0, 0.0]


def test_the_ticker_counts_overruns():
    ticker = Ticker(0.01)
    time.sleep(0.03)
    ticker.wait()
    ticker.wait()
    assert ticker.overruns == 1
