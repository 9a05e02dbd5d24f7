"""The real-time executor (fasa.executor) at wall-clock rate: the shipped PickCube U-Net (DDIM K = 16, act_horizon
8, on ONNX Runtime) drives the real ManiSkill3 PickCube-v1 env paced by a 20 Hz clock, the policy computing its
chunks on the executor's thread meanwhile. No tick may find the queue empty, and the queue stays within one
window."""

from collections import deque
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
PERIOD = 0.05
"""ManiSkill3's control rate, 20 Hz."""


def _episode(executor, env, seed, max_ticks):
    """One wall-clock episode: the newest two frames as the observation, every tick paced by the executor's clock."""
    from fasa.episodes import request_seed
    from fasa.executor import control_loop

    frames = deque([env.reset(seed)] * 2, maxlen=2)
    state = {"success": False}

    def observe():
        return np.stack(frames), env.force()

    def apply(action):
        step = env.step(action)
        frames.append(step.frame)
        state["success"] = state["success"] or step.success
        return step.done or step.success

    executor.reset(generator=lambda request: torch.Generator().manual_seed(request_seed(seed, request)))
    return control_loop(executor, observe, apply, max_ticks=max_ticks), state["success"]


def test_the_executor_drives_pickcube_at_20_hz_without_a_stall(maniskill):
    import threading

    from fasa.envs.registry import make_adapter
    from fasa.executor import AsyncExecutor
    from fasa.modes import mode_config
    from fasa.policies.diffusion_policy import DiffusionPolicy
    from fasa.runtime import FASARuntime

    policy = DiffusionPolicy.load(POLICY)
    policy.use_sampler("ddim", 16)
    # ONNX Runtime (the base install's fastest engine here): the clock is the test's, and a loaded machine's traced
    # torch can take the whole queue
    policy.use_engine("onnxruntime")
    runtime = FASARuntime(policy, mode_config("baseline", 16, policy.fasa_stats))
    env = make_adapter("PickCube-v1")  # its horizon of 100 steps: 5 s at 20 Hz
    try:
        with AsyncExecutor(runtime, PERIOD, hold=env.hold_action) as executor:
            frame = env.reset(1000)
            executor.warm_up(np.stack([frame, frame]), env.force())
            episodes = [_episode(executor, env, seed, max_ticks=None) for seed in (1000, 1001)]
    finally:
        env.close()
    assert not any(t.name == "fasa-executor" and t.is_alive() for t in threading.enumerate())
    stats = executor.stats
    assert stats.stalls == 0, [r for r in stats.requests if r.late]
    low, high = stats.queue_bounds
    assert low >= 1 and high <= policy.guide_horizon  # 15 actions: the window from the newest observation
    for episode, _ in episodes:
        assert episode.ticks >= 16 and len(episode.requests) >= 2
        later = [r for r in episode.requests[1:] if r.arrived is not None]
        assert later and all(1 <= r.delay <= executor.limit == 7 for r in later)
        # no chunk waited on a stall: it ran from the index of its arrival (a chunk later than its D planned runs
        # on the soft part of its overlap, which the robot executed from the chunk before)
        assert all(r.start == r.arrived and r.steps == 16 for r in later)
        assert all(np.isfinite(r.seam_jump) for r in later)
