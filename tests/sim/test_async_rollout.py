"""`fasa eval --delay D --execution sync|naive|rtc` on the shipped PickCube U-Net in the real ManiSkill3 simulator.

At D = 0 every execution must be today's rollout bit for bit: the same actions as the synchronous loop the harness
ran before the option (copied below as it was), and the same episode as the committed knee run's baseline line. At
D > 0 the chunks run as fasa.request says: sync stalls, naive and rtc do not, and rtc's chunks begin with the
actions the robot ran while they were computed.
"""

import json
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from fasa.envs.base import EnvAdapter

pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
KNEE = ROOT / "results" / "knee" / "PickCube-v1-ddim-16"
SEED = 1000


class Logged(EnvAdapter):
    """An adapter that logs every action it is given, around another."""

    def __init__(self, inner):
        self.inner, self.actions = inner, []
        self.task, self.max_episode_steps, self.uses_images = inner.task, inner.max_episode_steps, inner.uses_images

    obs_dim = property(lambda self: self.inner.obs_dim)
    act_dim = property(lambda self: self.inner.act_dim)

    def reset(self, seed):
        self.actions = []
        return self.inner.reset(seed)

    def step(self, action):
        self.actions.append(np.array(action))
        return self.inner.step(action)

    def observation(self):
        return self.inner.observation()

    def force(self):
        return self.inner.force()

    def qpos_qvel(self):
        return self.inner.qpos_qvel()

    def hold_action(self, last=None):
        return self.inner.hold_action(last)


def todays_loop(runtime, env, seed):
    """fasa.eval.rollout.run_episode as it was before --delay (its loop, without the record)."""
    import torch

    from fasa.episodes import request_seed

    frames = deque([env.reset(seed)] * 2, maxlen=2)
    runtime.reset()
    done, request, steps, success, env_steps = False, 0, [], False, 0
    while not done:
        sensed = env.force()
        generator = torch.Generator().manual_seed(request_seed(seed, request))
        result = runtime.act(np.stack(frames), force=sensed, generator=generator)
        steps.append(result.steps)
        request += 1
        for action in result.actions:
            step = env.step(action)
            frames.append(step.frame)
            env_steps += 1
            success = success or step.success
            done = step.done or success
            if done:
                break
    return success, env_steps, steps


@pytest.fixture(scope="module")
def shipped():
    import torch

    from fasa import FASAConfig, FASARuntime
    from fasa.envs.maniskill import make_adapter
    from fasa.policies.diffusion_policy import DiffusionPolicy

    torch.set_num_threads(1)
    policy = DiffusionPolicy.load(POLICY)
    policy.use_sampler("ddim", 16)
    policy.trace_for_inference()  # the knee run's engine
    env = Logged(make_adapter("PickCube-v1"))
    yield FASARuntime(policy, FASAConfig(base_steps=16, mode="baseline")), env
    env.inner.close()


def test_at_delay_zero_every_execution_is_todays_episode_bit_for_bit(maniskill, shipped):
    from fasa.eval.rollout import run_episode

    runtime, env = shipped
    today = todays_loop(runtime, env, SEED)
    today_actions = np.stack(env.actions)
    committed = json.loads((KNEE / "episodes.jsonl").open().readline())
    assert (committed["mode"], committed["seed"]) == ("baseline", SEED)
    assert today == (committed["success"], committed["env_steps"], committed["steps"])
    for execution in ("sync", "naive", "rtc"):
        record = run_episode(runtime, env, SEED, delay=0, execution=execution)
        assert (record.success, record.env_steps, record.steps) == today
        assert np.array_equal(np.stack(env.actions), today_actions)
        assert record.motion_index == pytest.approx(committed["motion_index"], abs=1e-4)
        assert record.stall_steps == record.startup_steps == 0
        assert record.steps_to_success == record.env_steps and record.execution == [execution] * len(record.steps)
        assert record.seam_jump[0] is None and all(x > 0 for x in record.seam_jump[1:])


def test_delayed_executions_stall_or_run_on_and_rtc_keeps_what_ran(maniskill, shipped):
    from fasa.eval.rollout import run_episode

    runtime, env = shipped
    delay = 3
    sync = run_episode(runtime, env, SEED, delay=delay, execution="sync")
    holds = [a for a in env.actions if np.all(a[:3] == 0)]
    # D hold steps before every chunk, counted in the episode's steps (the last hold may end it)
    assert sync.startup_steps == delay and delay * (len(sync.steps) - 2) < sync.stall_steps <= delay * (
        len(sync.steps) - 1
    )
    assert len(holds) == sync.startup_steps + sync.stall_steps and sync.env_steps == len(env.actions)
    assert sync.env_steps > 57  # today's episode at D = 0 took 57 steps: the stalls slow it down

    act, asked = runtime.act, []

    def recording(*args, **kwargs):
        result = act(*args, **kwargs)
        asked.append((kwargs.get("guide"), result.actions))
        return result

    runtime.act = recording
    try:
        rtc = run_episode(runtime, env, SEED, delay=delay, execution="rtc")
    finally:
        del runtime.act
    assert rtc.stall_steps == 0 and rtc.startup_steps == delay
    assert len(asked) == len(rtc.steps) >= 3
    for (_, previous), (guide, chunk) in zip(asked, asked[1:], strict=False):
        assert guide.length == 15 and guide.target is not None
        np.testing.assert_array_equal(guide.target, previous[8:])  # the previous chunk past act_horizon
        np.testing.assert_allclose(chunk[:delay], previous[8 : 8 + delay], atol=1e-5)  # the hard prefix
    # the robot ran those very actions: each seam is the new chunk's index D after them
    ran = np.stack(env.actions)
    np.testing.assert_array_equal(ran[:delay, :3], 0)  # the startup hold
    np.testing.assert_array_equal(ran[delay : delay + 8], asked[0][1][:8])
    np.testing.assert_array_equal(ran[delay + 8 : delay + 8 + delay], asked[0][1][8 : 8 + delay])
    np.testing.assert_array_equal(ran[delay + 8 + delay : delay + 16], asked[1][1][delay:8])
