"""LIBERO behind the EnvAdapter (fasa.envs.libero) in .venv-libero (`make test-libero`): one short episode per suite,
episodes as functions of (task, seed) on the bundled init states, the hold action, the opt-in force, the cameras,
and `fasa eval --task libero_spatial/0` end to end."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="LIBERO is not installed here (make libero; make test-libero)")

from fasa.envs import libero as libero_env  # noqa: E402
from fasa.envs.registry import LIBERO_SUITES, make_adapter  # noqa: E402

pytestmark = pytest.mark.libero
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def spatial():
    env = make_adapter("libero_spatial/0", force=True)
    yield env
    env.close()


@pytest.mark.parametrize("suite", LIBERO_SUITES)
def test_one_short_episode_per_suite(suite):
    with make_adapter(f"{suite}/0", max_episode_steps=3) as env:
        frame = env.reset(1000)
        assert frame.dtype == np.float32 and frame.shape == (env.obs_dim,) and np.isfinite(frame).all()
        assert env.act_dim == 7 and env.instruction and env.goal_state and env.force() is None
        assert env.init_state_index(1000) == 0 and len(env.init_states) == libero_env.INIT_STATES
        steps = [env.step(env.hold_action()) for _ in range(3)]
        assert [s.done for s in steps] == [False, False, True] and not any(s.success for s in steps)
        assert steps[-1].frame.shape == frame.shape


def test_an_episode_is_a_function_of_task_and_seed(spatial):
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 7))

    def episode(seed):
        frames = [spatial.reset(seed)] + [spatial.step(a).frame for a in actions]
        return np.stack(frames), spatial.force()

    first, force = episode(1000)
    other, _ = episode(1001)
    again, force_again = episode(1000)
    assert np.array_equal(first, again) and np.array_equal(force, force_again)
    assert not np.allclose(first[0], other[0])  # another init state
    assert np.array_equal(spatial.reset(1050), first[0])  # seed % 50: the 50 bundled init states


def test_episode_i_starts_from_the_bundled_init_state_i(spatial, monkeypatch):
    monkeypatch.setattr(libero_env, "SETTLE_STEPS", 0)
    spatial.reset(1003)
    state = spatial.env.sim.get_state().flatten()
    assert np.allclose(state[1:], spatial.init_states[3][1:])  # qpos and qvel (the time restarts)


def test_sampled_initial_states_are_no_evaluation_state():
    with make_adapter("libero_spatial/0", initial_states="sampled") as env:
        assert env.init_state_index(0) is None
        first, again, other = env.reset(0), env.reset(0), env.reset(1)
        assert np.array_equal(first, again) and not np.allclose(first, other)


def test_the_hold_action_keeps_the_robot_still(spatial):
    spatial.reset(1000)
    start = spatial.raw_observation["robot0_eef_pos"].copy()
    hold = spatial.hold_action()
    assert hold.tolist() == [0, 0, 0, 0, 0, 0, -1]
    assert spatial.hold_action(np.array([0.3, 0, 0, 0, 0, 0, 1.0]))[-1] == 1.0
    for _ in range(10):
        spatial.step(hold)
    assert np.linalg.norm(spatial.raw_observation["robot0_eef_pos"] - start) < 5e-3


def test_force_is_opt_in_and_f_t_shaped(spatial):
    spatial.reset(1000)
    force = spatial.force()
    assert force.shape == (6,) and np.isfinite(force).all()
    assert np.allclose(force, 0)  # the open gripper touches nothing at the start
    assert spatial.wrist_force().shape == (3,)
    qpos, qvel = spatial.qpos_qvel()
    assert qpos.shape == qvel.shape == (libero_env.NUM_JOINTS,)


def test_cameras_render_only_when_asked():
    with make_adapter("libero_spatial/0", obs_mode="rgb", image_size=64, cameras=libero_env.CAMERAS) as env:
        state, image = env.reset(1000)
        assert env.uses_images and state.shape == (env.obs_dim,)
        assert image.dtype == np.uint8 and image.shape == (64, 128, 3) and image.std() > 5
        state, image = env.step(env.hold_action()).frame
        assert image.shape == (64, 128, 3)


def test_fasa_eval_runs_a_libero_task(tmp_path, monkeypatch):
    from fasa.cli import main

    monkeypatch.chdir(ROOT)
    out = tmp_path / "eval"
    policy = "tests/libero/state_policy.py:make_policy"
    main(
        ["eval", "--task", "libero_spatial/0", "--policy-format", "python", "--policy", policy, "--modes", "baseline"]
        + ["--episodes", "1", "--max-episode-steps", "16", "--out", str(out)]
    )
    (line,) = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert (line["seed"], line["env_steps"], line["success"]) == (1000, 16, False)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task"] == "libero_spatial-0"


@pytest.mark.parametrize("task", ["libero_spatial/0", "libero_object/0", "libero_goal/8", "libero_10/0"])
def test_the_scripted_expert_solves_one_task_per_suite(task):
    from fasa.data.experts.libero import expert_episode, supports

    with make_adapter(task) as env:
        assert supports(env.goal_state)
        frames, actions, success = expert_episode(env, 1000)
        assert success and len(actions) < env.max_episode_steps
        assert frames.shape == (len(actions) + 1, env.obs_dim) and actions.shape[1] == 7
        assert np.abs(actions).max() <= 1.0


def test_the_expert_names_a_goal_it_has_no_primitive_for():
    from fasa.data.experts.libero import PickPlaceExpert
    from fasa.errors import UsageError

    with make_adapter("libero_goal/0") as env:  # open the middle drawer
        env.reset(1000)
        with pytest.raises(UsageError, match="no scripted primitive"):
            PickPlaceExpert(env)
