"""The Meta-World adapter in the real MuJoCo simulator: an episode is a function of (task, seed),
F_t is the finger pads' contact force, the state and the success flag are what the interface says."""

import warnings

import numpy as np
import pytest

from fasa.envs.base import EnvAdapter

pytestmark = pytest.mark.sim


def _expert_episode(env, expert, seed: int, limit: int = 500):
    """Frames, forces and successes of the scripted expert's episode on ``seed`` (up to ``limit`` steps)."""
    frames, forces, successes = [env.reset(seed)], [env.force()], []
    for _ in range(limit):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn that they exceed [-1, 1]
            action = expert.get_action(env.raw_observation)
        step = env.step(action)
        frames.append(step.frame)
        forces.append(env.force())
        successes.append(step.success)
        if step.done or step.success:
            break
    return np.stack(frames), np.stack(forces), successes


@pytest.fixture(scope="module")
def pick_place(metaworld):
    from fasa.envs.metaworld import expert_policy
    from fasa.envs.registry import make_adapter

    env = make_adapter("metaworld/pick-place-v3")
    yield env, expert_policy("pick-place-v3")
    env.close()


def test_the_state_leads_with_the_arm_joints(pick_place):
    from fasa.envs.metaworld import STATE_DIM

    env, _ = pick_place
    assert isinstance(env, EnvAdapter) and env.family == "metaworld" and env.task == "pick-place-v3"
    frame = env.reset(3)
    assert frame.dtype == np.float32 and frame.shape == (env.obs_dim,) == (STATE_DIM,) == (57,)
    assert env.act_dim == 4 and env.max_episode_steps == 500
    qpos, qvel = env.qpos_qvel()
    assert qpos.shape == qvel.shape == (9,)
    np.testing.assert_array_equal(frame[:9], qpos.astype(np.float32))
    np.testing.assert_array_equal(frame[9:18], qvel.astype(np.float32))
    np.testing.assert_array_equal(frame[18:], env.raw_observation.astype(np.float32))
    assert np.any(frame[-3:] != 0), "the goal is observed (MT10's setting)"
    assert env.observation() is frame


def test_an_episode_is_a_function_of_task_and_seed(pick_place):
    from fasa.envs.registry import make_adapter

    env, expert = pick_place
    seeds = (11, 12)
    forward = {seed: _expert_episode(env, expert, seed, 60) for seed in seeds}
    other = make_adapter("pick-place-v3")
    backward = {seed: _expert_episode(other, expert, seed, 60) for seed in reversed(seeds)}
    again = _expert_episode(env, expert, seeds[0], 60)  # after the others, in the same env
    other.close()
    for seed in seeds:
        for a, b in zip(forward[seed], backward[seed], strict=True):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(forward[seeds[0]], again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(forward[seeds[0]][0][0], forward[seeds[1]][0][0]), "seeds place the object differently"


def test_force_is_zero_before_contact_and_the_grasp_squeezes(pick_place):
    env, expert = pick_place
    frames, forces, successes = _expert_episode(env, expert, 5)
    assert successes[-1], "the scripted expert solves pick-place"
    norms = np.linalg.norm(forces, axis=1)
    assert forces.shape[1] == 6
    assert norms[0] == 0.0 and norms[:10].max() == 0.0, "no contact while the gripper approaches"
    grasp = int(np.argmax(norms > 1.0))
    assert grasp > 10 and norms[-1] > 1.0, "the pads touch the object and hold it to the end"
    left, right = forces[-1, :3], forces[-1, 3:]
    assert np.dot(left, right) < 0, "the object pushes the two pads apart"
    # the force on the left pad points from the object to the pad
    data = env.env.data
    assert np.dot(left, data.body("leftpad").xpos - data.body("obj").xpos) > 0


def test_success_comes_from_info_and_the_horizon_ends_an_episode(metaworld):
    from fasa.envs.metaworld import expert_policy
    from fasa.envs.registry import make_adapter

    env = make_adapter("reach-v3")
    _, _, successes = _expert_episode(env, expert_policy("reach-v3"), 0)
    assert successes[-1] and not any(successes[:-1])
    short = make_adapter("reach-v3", max_episode_steps=3)
    short.reset(0)
    done = [short.step(np.zeros(4)).done for _ in range(3)]
    assert done == [False, False, True]
    env.close()
    short.close()


def test_a_policy_rolls_through_the_same_rollout(metaworld):
    """run_episode drives a Meta-World adapter as it drives ManiSkill3: same code, same determinism."""
    import torch

    from fasa import FASAConfig, FASARuntime
    from fasa.envs.registry import make_adapter
    from fasa.eval.rollout import run_episode
    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig

    torch.manual_seed(0)
    config = DiffusionPolicyConfig(obs_dim=57, act_dim=4, down_dims=(16, 32, 64), num_inference_steps=4)
    policy = DiffusionPolicy(config).eval()
    policy.use_sampler("ddim", 4)
    runtime = FASARuntime(policy, FASAConfig(base_steps=4))
    env = make_adapter("push-v3", max_episode_steps=24)
    first = run_episode(runtime, env, 1000)
    second = run_episode(runtime, env, 1000)
    assert first.env_steps == 24 and len(first.steps) == 3 and not first.success
    assert (first.steps, first.force_norm, first.motion_index) == (second.steps, second.force_norm, second.motion_index)
    env.close()
