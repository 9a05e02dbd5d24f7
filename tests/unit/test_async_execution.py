"""`fasa eval --delay D --execution sync|naive|rtc`: the timing of fasa.eval.rollout.run_episode on a fake env and a
fake policy whose actions name their request and index, and the guide through FASARuntime and DiffusionPolicy."""

from dataclasses import asdict

import numpy as np
import pytest
import torch

from fasa import FASAConfig, FASARuntime
from fasa.envs.base import EnvAdapter, Step
from fasa.errors import UsageError
from fasa.eval.rollout import run_episode, seam
from fasa.policy_protocol import Encoding
from fasa.request import Guide, rtc_weights

H, WINDOW, HOLD = 4, 7, -1.0
"""act_horizon, the actions a guided chunk may hold (guide_horizon), and the fake's hold value."""


class Clock(EnvAdapter):
    """An env whose state is the number of steps taken; it logs every action, solved at ``solve_at`` steps."""

    family, task, max_episode_steps = "fake", "clock", 40

    def __init__(self, solve_at=None):
        self.solve_at, self.actions, self.steps = solve_at, [], 0

    obs_dim = property(lambda self: 1)
    act_dim = property(lambda self: 2)

    def reset(self, seed):
        self.actions, self.steps = [], 0
        return np.zeros(1, dtype=np.float32)

    def step(self, action):
        self.actions.append(np.array(action, dtype=float))
        self.steps += 1
        frame = np.full(1, self.steps, dtype=np.float32)
        return Step(frame, self.steps == self.solve_at, self.steps >= self.max_episode_steps)

    def observation(self):
        return np.full(1, self.steps, dtype=np.float32)

    def force(self):
        return None

    def qpos_qvel(self):
        return np.zeros(1), np.zeros(1)

    def hold_action(self, last=None):
        return np.array([HOLD, 0.0 if last is None else last[1]])


class Labelled:
    """A policy whose action i of request r is (100 r + i, time of the observation); under a guide it keeps the
    target where the weight is 1 (what inpainting promises) and records every guide."""

    base_steps = 4
    obs_horizon = 1
    action_shape = (H, 2)
    guide_horizon = WINDOW

    def __init__(self):
        self.requests, self.guides, self.seen = 0, [], []

    def encode(self, observation):
        self.seen.append(int(observation[-1, 0]))
        return Encoding(condition=None, qpos=np.zeros(2), qvel=np.zeros(2))

    def generate(self, encoding, num_steps, generator=None, guide=None):
        length = H if guide is None else guide.length
        chunk = np.stack([[100 * self.requests + i, self.seen[-1]] for i in range(length)]).astype(float)
        self.requests += 1
        self.guides.append(guide)
        if guide is not None and guide.target is not None:
            hard = np.asarray(guide.weights) >= 1
            chunk[: len(hard)][hard] = guide.target[hard]
        return chunk


class Unguided(Labelled):
    """The same policy without the guide keyword: it returns its chunk of H actions, no more."""

    def generate(self, encoding, num_steps, generator=None):
        return super().generate(encoding, num_steps, generator)


def _episode(delay, execution, policy=None, env=None, **kwargs):
    policy, env = policy or Labelled(), env or Clock()
    record = run_episode(
        FASARuntime(policy, FASAConfig(base_steps=4)), env, 7, delay=delay, execution=execution, **kwargs
    )
    return record, env.actions, policy


def _labels(actions):
    return [("hold" if a[0] == HOLD else int(a[0])) for a in actions]


def test_at_delay_zero_every_execution_is_the_synchronous_rollout():
    record, actions, policy = _episode(0, "sync")
    assert _labels(actions)[:9] == [0, 1, 2, 3, 100, 101, 102, 103, 200]
    assert all(g is None for g in policy.guides)  # today's requests: no guide passed
    for execution in ("naive", "rtc"):
        other, other_actions, other_policy = _episode(0, execution)
        assert all(g is None for g in other_policy.guides)
        assert np.array_equal(np.stack(actions), np.stack(other_actions))
        mine, theirs = asdict(record), asdict(other)
        for key in ("latency_ms", "controller_us", "encode_ms", "execution", "force_norm"):  # timings, NaN
            mine.pop(key), theirs.pop(key)
        assert mine == theirs
        assert other.execution == [execution] * len(other.steps)
    assert record.stall_steps == record.startup_steps == 0 and record.delay == [0] * 10


def test_sync_holds_for_the_delay_at_every_request():
    record, actions, policy = _episode(2, "sync")
    assert _labels(actions)[:14] == ["hold", "hold", 0, 1, 2, 3, "hold", "hold", 100, 101, 102, 103, "hold", "hold"]
    assert policy.seen[:3] == [0, 6, 12]  # every act_horizon + D steps, from the newest observation
    assert record.startup_steps == 2 and record.stall_steps == 2 * (len(record.steps) - 1) - (40 - record.env_steps)
    assert record.env_steps == 40  # the holds count in the time limit
    assert all(g is None for g in policy.guides)


@pytest.mark.parametrize("execution", ["naive", "rtc"])
def test_naive_and_rtc_run_the_previous_chunk_on_and_the_new_one_from_the_index_of_now(execution):
    delay = 2
    record, actions, policy = _episode(delay, execution)
    labels = _labels(actions)
    # the first chunk from 0 after the startup hold; then each chunk from index D, the previous one running on
    assert labels[:16] == ["hold", "hold", 0, 1, 2, 3, 4, 5, 102, 103, 104, 105, 202, 203, 204, 205]
    assert policy.seen[:4] == [0, 6, 10, 14]  # request r >= 1 at D + r * act_horizon
    assert record.startup_steps == 2 and record.stall_steps == 0
    lengths = {g.length for g in policy.guides}
    assert lengths == ({H + delay} if execution == "naive" else {WINDOW})
    # every executed action is meant for the step it runs at: request r's index i at its observation's time + i
    for step, action in enumerate(actions[2:], start=2):
        request, index = divmod(int(action[0]), 100)
        assert action[1] + index == step - (delay if request == 0 else 0)


def test_rtc_asks_for_the_actions_run_meanwhile_frozen_and_the_rest_of_the_overlap_soft():
    delay = 3
    record, actions, policy = _episode(delay, "rtc")
    first, second = policy.guides[0], policy.guides[1]
    assert first.target is None  # the first request has no previous chunk
    assert second.length == WINDOW and second.target.shape == (WINDOW - H, 2)
    np.testing.assert_array_equal(second.target[:, 0], [4, 5, 6])  # the first chunk past act_horizon
    np.testing.assert_array_equal(second.weights, rtc_weights(WINDOW - H, delay))
    assert list(second.weights[:delay]) == [1.0] * delay
    # the seam is the switch from the actions run meanwhile to the new chunk at index D: no jump under inpainting
    assert _labels(actions)[delay + H : delay + H + delay] == [4, 5, 6]
    assert record.seam_jump[0] is None and record.seam_jump[1] == pytest.approx(np.linalg.norm([103 - 6, 7 - 0]))


def test_a_delay_past_the_window_is_refused_naming_the_limit():
    with pytest.raises(UsageError, match="--delay 4 exceeds the limit 3") as error:
        _episode(4, "naive")
    assert "\n" not in str(error.value)
    _episode(3, "naive")


def test_rtc_needs_a_policy_that_takes_a_guide_and_naive_runs_one_without():
    with pytest.raises(UsageError, match="cannot inpaint"):
        _episode(2, "rtc", policy=Unguided())
    record, actions, _ = _episode(2, "naive", policy=Unguided())
    # its chunks hold act_horizon actions: it runs act_horizon - D of each, the last D while the next is computed
    assert _labels(actions)[:10] == ["hold", "hold", 0, 1, 2, 3, 102, 103, 202, 203]
    with pytest.raises(UsageError, match="exceeds the limit 2"):
        _episode(3, "naive", policy=Unguided())


def test_steps_to_success_and_the_stop_at_success():
    record, actions, _ = _episode(2, "naive", env=Clock(solve_at=13))
    assert record.success and record.steps_to_success == record.env_steps == 13 == len(actions)
    record, _, _ = _episode(1, "sync", env=Clock(solve_at=13), stop_on_success=False)
    assert record.steps_to_success == 13 and record.env_steps == 40


def test_the_seam_is_the_switch_against_the_change_within_the_chunk():
    chunk = np.array([[1.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    assert seam(None, chunk) == (None, 1.5)
    assert seam(np.array([1.0, 0.0]), chunk) == (0.0, 1.5)
    assert seam(np.array([-2.0, 4.0]), chunk[:1]) == (5.0, None)


# -- the guide through the runtime and a Diffusion Policy --------------------------------------------------------


def small_policy(objective="ddpm", sampler="ddim"):
    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
    from fasa.policies.normalization import Normalizer

    torch.manual_seed(0)
    extra = {"denoiser": "dit", "objective": "flow", "sampler": "euler"} if objective == "flow" else {}
    config = DiffusionPolicyConfig(
        obs_dim=30, act_dim=4, down_dims=(16, 32, 64), num_inference_steps=6, action_normalization="minmax", **extra
    )
    scale = Normalizer(np.array([0.1, -0.2, 0.0, 0.3]), np.array([0.5, 0.8, 1.0, 0.7]))
    policy = DiffusionPolicy(config, obs_mean=np.zeros(30), obs_std=np.ones(30), action_scale=scale).eval()
    if objective != "flow":
        policy.use_sampler(sampler, 6)
    return policy


@pytest.mark.parametrize(
    ("objective", "sampler"), [("ddpm", "ddpm"), ("ddpm", "ddim"), ("ddpm", "dpm"), ("flow", "euler")]
)
def test_a_diffusion_policy_returns_the_guided_length_with_the_executed_actions_kept(objective, sampler):
    policy = small_policy(objective, sampler)
    observation = np.random.default_rng(0).normal(size=(2, 30)).astype(np.float32)
    runtime = FASARuntime(policy, FASAConfig(base_steps=6, mode="baseline"))  # every request at 6 steps
    today = runtime.act(observation, generator=torch.Generator().manual_seed(1)).actions
    assert policy.guide_horizon == 15 and today.shape == (8, 4)
    longer = runtime.act(observation, generator=torch.Generator().manual_seed(1), guide=Guide(11)).actions
    assert longer.shape == (11, 4)
    np.testing.assert_array_equal(longer[:8], today)  # the same sample, more of its window
    target = np.random.default_rng(2).uniform(-0.3, 0.3, size=(7, 4)) * 0.5 + np.array([0.1, -0.2, 0.0, 0.3])
    weights = rtc_weights(7, 3)
    guided = runtime.act(
        observation, generator=torch.Generator().manual_seed(1), guide=Guide(15, target, weights)
    ).actions
    assert guided.shape == (15, 4)
    np.testing.assert_allclose(guided[:3], target[:3], rtol=0, atol=1e-5)  # in the env's units: denormalized back
    assert not np.allclose(guided[:3], longer[:3], atol=1e-3)
    soft = slice(3, 7)
    assert np.abs(guided[soft] - target[soft]).mean() < np.abs(longer[soft] - target[soft]).mean()


def test_a_guide_longer_than_the_window_is_refused():
    policy = small_policy()
    encoding = policy.encode(np.zeros((2, 30), dtype=np.float32))
    with pytest.raises(ValueError, match="exceeds the window's 15"):
        policy.generate(encoding, 2, guide=Guide(16))


def test_the_probe_modes_take_the_guide_too():
    from fasa.modes import mode_config

    policy = small_policy()
    runtime = FASARuntime(policy, mode_config("probe", 6, None))
    target, weights = np.full((7, 4), 0.1), rtc_weights(7, 2)
    result = runtime.act(
        np.zeros((2, 30), dtype=np.float32),
        generator=torch.Generator().manual_seed(0),
        guide=Guide(15, target, weights),
    )
    assert result.probe is not None and result.actions.shape == (15, 4)
    np.testing.assert_allclose(result.actions[:2], target[:2], atol=1e-5)


def test_rtcs_own_autograd_guidance_pulls_the_prefix_toward_what_ran_on_the_eager_module_only():
    policy = small_policy("flow", "euler")
    encoding = policy.encode(np.random.default_rng(0).normal(size=(2, 30)).astype(np.float32))
    target = np.tile(np.array([0.3, -0.5, 0.4, 0.6]), (7, 1))
    guide = Guide(15, target, rtc_weights(7, 3))
    free = policy.generate(encoding, 8, torch.Generator().manual_seed(4), guide=Guide(15))
    inpainted = policy.generate(encoding, 8, torch.Generator().manual_seed(4), guide=guide)
    guided = policy.use_guidance("autograd").generate(encoding, 8, torch.Generator().manual_seed(4), guide=guide)
    assert guided.shape == (15, 4) and np.isfinite(guided).all()
    assert not np.allclose(guided, inpainted, atol=1e-4)  # another method, not the forward-only blend
    near, far = np.abs(guided[:3] - target[:3]).mean(), np.abs(free[:3] - target[:3]).mean()
    assert near < 0.5 * far
    # without a target the autograd path is not taken: the same chunk as the forward-only policy's
    np.testing.assert_array_equal(policy.generate(encoding, 8, torch.Generator().manual_seed(4), guide=Guide(15)), free)
    policy.use_engine("traced")
    with pytest.raises(ValueError, match="eager module"):
        policy.generate(encoding, 8, guide=guide)
    with pytest.raises(ValueError, match="flow-matching form"):
        small_policy().use_guidance("autograd")
