"""An episode is a function of (task, policy, mode, seed): not of what its worker ran before.

Runs the shipped PickCube policy in the real simulator at a few DDIM steps (quick), in
different orders and with one and two workers, and compares the episodes exactly.
"""

import json
from pathlib import Path

import pytest

from fasa.errors import UsageError
from fasa.eval.evaluate import EvalArgs, evaluate
from fasa.eval.results import EPISODES_FILE, RUN_FILE, SUMMARY_FILE
from fasa.eval.rollout import ROLLOUT_VERSION

pytestmark = pytest.mark.sim
POLICY = Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1"
SEEDS = (1000, 1001, 1002)


def _outcome(record) -> tuple:
    return record.success, record.env_steps, tuple(record.steps)


def test_episodes_do_not_depend_on_the_episodes_before_them(maniskill):
    import torch

    from fasa import FASAConfig, FASARuntime
    from fasa.envs.maniskill import make_env
    from fasa.eval.rollout import run_episode
    from fasa.policies.diffusion_policy import DiffusionPolicy

    torch.set_num_threads(1)
    policy = DiffusionPolicy.load(POLICY)
    policy.use_sampler("ddim", 4)
    runtime = FASARuntime(policy, FASAConfig(base_steps=4))
    forward_env, backward_env = make_env("PickCube-v1"), make_env("PickCube-v1")
    forward = {seed: _outcome(run_episode(runtime, forward_env, seed)) for seed in SEEDS}
    backward = {seed: _outcome(run_episode(runtime, backward_env, seed)) for seed in reversed(SEEDS)}
    assert forward == backward
    # and an episode run again in the same env, after the others, is the same episode again
    assert _outcome(run_episode(runtime, forward_env, SEEDS[0])) == forward[SEEDS[0]]
    forward_env.close()
    backward_env.close()


def _lines(folder: Path) -> dict:
    lines = [json.loads(x) for x in (folder / EPISODES_FILE).read_text().splitlines()]
    return {(x["mode"], x["episode"]): (x["success"], x["env_steps"], x["steps"]) for x in lines}


def test_one_worker_and_two_workers_give_the_same_episodes(maniskill, tmp_path):
    common = dict(task="PickCube-v1", episodes=3, sampler="ddim", base_steps=4, policy=POLICY)
    one = evaluate(EvalArgs(modes=("baseline", "fasa"), workers=1, out=tmp_path / "one", **common))
    two = evaluate(EvalArgs(modes=("fasa", "baseline"), workers=2, out=tmp_path / "two", **common))
    assert _lines(tmp_path / "one") == _lines(tmp_path / "two")
    assert len(_lines(tmp_path / "one")) == 6
    for mode in ("baseline", "fasa"):
        assert one["modes"][mode]["success_rate"] == two["modes"][mode]["success_rate"]
    run = json.loads((tmp_path / "two" / RUN_FILE).read_text())
    assert run["rollout"] == ROLLOUT_VERSION == one["rollout"]
    assert {"git_commit", "fasa_version", "machine", "cpu"} <= set(run)


def test_a_run_of_the_old_rollout_is_not_resumed(maniskill, tmp_path):
    args = EvalArgs(
        task="PickCube-v1",
        modes=("baseline",),
        episodes=1,
        sampler="ddim",
        base_steps=2,
        policy=POLICY,
        out=tmp_path / "old",
    )
    evaluate(args)
    run_path = tmp_path / "old" / RUN_FILE
    run = json.loads(run_path.read_text())
    del run["rollout"]  # what run.json looked like before the field (rollout 1)
    run_path.write_text(json.dumps(run))
    (tmp_path / "old" / SUMMARY_FILE).unlink()
    with pytest.raises(UsageError, match="rollout 1"):
        evaluate(args)


def test_a_damaged_episodes_file_is_refused_and_kept(maniskill, tmp_path):
    args = EvalArgs(
        task="PickCube-v1",
        modes=("baseline",),
        episodes=2,
        sampler="ddim",
        base_steps=2,
        policy=POLICY,
        out=tmp_path / "run",
    )
    evaluate(args)
    (tmp_path / "run" / SUMMARY_FILE).unlink()
    path = tmp_path / "run" / EPISODES_FILE
    first, second = path.read_text().splitlines()
    damaged = f"{first[:20]}\n{second}\n"
    path.write_text(damaged)
    with pytest.raises(UsageError, match="line 1"):
        evaluate(args)
    assert path.read_text() == damaged
