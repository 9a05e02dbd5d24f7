"""A policy written only against the README's protocol (tests/fixtures/readme_policy.py: base_steps, encode,
generate, none of the optional members) run from the command line: `fasa eval` in ManiSkill3 (paired modes, a
summary, a resume), `fasa serve` with openpi's client, `fasa calibrate` on recorded episodes, all through
``--policy-format python --policy FILE.py:FACTORY``; and the one-line refusals of a factory that is not one."""

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fasa.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = "tests/fixtures/readme_policy.py"
POLICY = f"{FIXTURE}:make_policy"
SAME = ("seed", "success", "env_steps", "steps", "s_min", "s_max", "motion_index", "delta_vision", "delta_force")
"""What a resumed episode line repeats (everything but timings)."""
# openpi's client holds its connection outside a with-block, which websockets 17 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(autouse=True)
def _at_the_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # --policy names the fixture relative to the checkout, as a user's shell would


def _fail(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: ") and len(err.splitlines()) == 1
    return err


@pytest.mark.parametrize("command", ["eval", "serve", "calibrate"])
@pytest.mark.parametrize(
    ("policy", "message"),
    [
        (f"{FIXTURE}:make_nothing", "make_nothing() returned a Half, which is no FASAPolicy: it lacks generate"),
        (f"{FIXTURE}:make_policies", f"{FIXTURE} has no attribute 'make_policies'"),
        ("fasa_no_such_package.policies:make_policy", "no module named 'fasa_no_such_package'"),
        ("tests/fixtures/no_such_file.py:make_policy", "no Python file tests/fixtures/no_such_file.py"),
        ("fasa.errors:UsageError", "lacks base_steps, encode, generate"),
        (FIXTURE, "takes MODULE:FACTORY or path/to/file.py:FACTORY"),
    ],
)
def test_a_factory_that_gives_no_policy_is_refused_in_one_line(command, policy, message, capsys):
    extra = ["--demos", "tests/fixtures"] if command == "calibrate" else []
    err = _fail([command, "--policy-format", "python", "--policy", policy, *extra], capsys)
    assert message in err


def test_sampling_it_does_not_have_is_refused(capsys):
    # no use_sampler: its own DDIM at K=10 only; no use_engine: it runs as it is
    assert "samples with own K=10 and has no use_sampler" in _fail(
        ["eval", "--policy-format", "python", "--policy", POLICY, "--base-steps", "4"], capsys
    )
    assert "has no use_engine" in _fail(
        ["eval", "--policy-format", "python", "--policy", POLICY, "--engine", "onnxruntime"], capsys
    )
    assert "one of ('fasa', 'python') for fasa serve" in _fail(
        ["serve", "--policy-format", "lerobot", "--policy", POLICY], capsys
    )


def test_the_optional_members_default_for_it_and_are_the_checkpoints_own_for_diffusion_policy():
    from fasa.policies.diffusion_policy import DiffusionPolicy
    from fasa.policies.formats import load_python_policy
    from fasa.runtime import policy_batching, policy_option

    mine = load_python_policy(POLICY)
    assert [policy_option(mine, n) for n in ("obs_horizon", "uses_images", "obs_dim", "action_shape")] == [
        1,
        False,
        None,
        None,
    ]
    assert policy_batching(mine) is None  # served one request at a time
    shipped = DiffusionPolicy.load(ROOT / "checkpoints" / "PickCube-v1")
    c = shipped.config
    assert policy_option(shipped, "obs_horizon") == c.obs_horizon == 2
    assert policy_option(shipped, "action_shape") == (c.act_horizon, c.act_dim) == (8, 4)
    assert policy_option(shipped, "obs_dim") == 42 and policy_option(shipped, "fasa_stats") is not None
    assert policy_batching(shipped).sample_shape == (c.pred_horizon, c.act_dim)


# -- fasa serve ------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def served():
    """`fasa serve --policy-format python` as a user starts it: its own process, loopback, a free port."""
    port = _free_port()
    command = [sys.executable, "-m", "fasa", "serve", "--policy-format", "python", "--policy", POLICY]
    process = subprocess.Popen(
        [*command, "--port", str(port), "--threads", "1"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"ws://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"fasa serve exited {process.returncode}: {process.stdout.read()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                break
        except OSError:
            time.sleep(0.5)
    yield url
    process.terminate()
    output, _ = process.communicate(timeout=30)
    assert process.returncode == 0, output  # SIGTERM drains and exits 0, as for a checkpoint
    assert "one request at a time (the policy has no batching())" in output


@pytest.mark.slow
def test_openpis_client_gets_the_in_process_actions_from_fasa_serve(served):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from fasa import FASARuntime
    from fasa.policies.formats import load_python_policy

    client = WebsocketClientPolicy(served)
    meta = client.get_server_metadata()
    assert meta["observation"] == {"state": {"shape": [1, None], "dtype": "float32"}}
    assert (meta["sampler"], meta["base_steps"], meta["mode"], meta["batching"]) == ("own", 10, "fasa", False)
    runtime = FASARuntime(load_python_policy(POLICY))
    runtime.reset()
    rng = np.random.default_rng(0)
    states = rng.normal(0, 0.5, (5, 1, 42)).astype(np.float32)
    steps = []
    for i, state in enumerate(states):
        force = np.array([0, 0, 2.0 * i, 0, 0, 0])
        reply = client.infer({"state": state, "force": force, "reset": i == 0, "seed": 7000 + i})
        here = runtime.act(state, force=force, generator=torch.Generator().manual_seed(7000 + i))
        assert np.array_equal(reply["actions"], here.actions.astype(np.float32))  # bit for bit
        assert reply["fasa"]["steps"] == here.steps and reply["fasa"]["request"] == i
        steps.append(reply["fasa"]["steps"])
    assert len(set(steps)) > 1  # FASA varied the README policy's step count
    # its encoder checks the state it was given (the server cannot: the policy does not say its length)
    with pytest.raises(RuntimeError, match="request failed: RuntimeError"):
        client.infer({"state": np.zeros((1, 41), np.float32), "reset": True})
    with pytest.raises(RuntimeError, match="state: expected a float32 array of shape \\[1, 'any'\\]"):
        client.infer({"state": np.zeros((2, 42), np.float32)})
    assert client.infer({"state": states[0], "reset": True})["actions"].shape == (8, 4)


def test_a_policy_with_batching_is_batched_and_each_connection_gets_its_own_actions():
    import asyncio

    from fasa import FASARuntime
    from fasa.policies.formats import load_python_policy
    from fasa.serve.protocol import Request
    from fasa.serve.server import load_service

    spec = f"{FIXTURE}:make_batching_policy"
    service = load_service(spec, sampler="own", base_steps=10, mode="fasa", max_batch=4, policy_format="python")
    assert service.batch is not None and service.metadata()["action_shape"] == [8, 4]
    assert service.metadata()["observation"]["state"]["shape"] == [1, 42]  # its obs_dim: checked by the server
    states = np.random.default_rng(3).normal(0, 0.5, (3, 1, 42)).astype(np.float32)
    sessions = [service.open_session() for _ in states]

    async def robots() -> list[dict]:  # three connections' requests submitted together
        requests = [Request({"state": state}, reset=True, seed=40 + i) for i, state in enumerate(states)]
        return await asyncio.gather(*(service.infer(s, r) for s, r in zip(sessions, requests, strict=True)))

    try:
        replies = asyncio.run(robots())
    finally:
        service.close()
    policy = load_python_policy(spec)
    for i, reply in enumerate(replies):
        alone = FASARuntime(policy).act(states[i], generator=torch.Generator().manual_seed(40 + i))
        np.testing.assert_allclose(reply["actions"], alone.actions, atol=1e-5)  # the denoiser's reductions alone
        assert reply["fasa"]["steps"] == alone.steps
    assert max(reply["server_timing"]["batch_max"] for reply in replies) > 1  # they shared denoiser calls


# -- fasa calibrate --------------------------------------------------------------------------


@pytest.mark.slow
def test_fasa_calibrate_replays_recorded_episodes_through_it(tmp_path, capsys):
    from test_calibrate import write_recorded

    rng = np.random.default_rng(1)
    walk = [np.cumsum(rng.normal(0, 0.1, (n, 42)), axis=0) for n in (17, 10)]
    demos = write_recorded(tmp_path / "PickCube-v1", [(3, walk[0]), (5, walk[1])])
    out = tmp_path / "calibration"
    argv = ["calibrate", "--policy-format", "python", "--policy", POLICY, "--demos", str(demos), "--out", str(out)]
    main([*argv, "--candidates", "static-2", "static-10", "fasa", "--threads", "1"])
    result = json.loads((out / "calibration.json").read_text())
    assert (result["sampler"], result["base_steps"], result["engine"]) == ("own", 10, "eager")
    # a request every 8 recorded steps (the chunk it returns), the one state it sees
    assert (result["obs_horizon"], result["act_horizon"]) == (1, 8)
    assert result["requests"] == 2 + 2 == len(range(0, 16, 8)) + len(range(0, 9, 8))
    table = result["candidates"]
    assert table["static-10"]["deviation"]["mean"] == 0.0  # K steps from the same noise: the reference itself
    assert table["static-2"]["deviation"]["mean"] > 0 and table["static-2"]["mean_steps"] == 2.0
    assert 1 <= table["fasa"]["mean_steps"] <= 10
    assert (out / "calibration.png").is_file()


# -- fasa eval -------------------------------------------------------------------------------


def _lines(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]


@pytest.mark.sim
def test_fasa_eval_runs_it_paired_summarizes_and_resumes(maniskill, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["eval", "--policy-format", "python", "--policy", POLICY, "--modes", "baseline", "fasa"]
    argv += ["--episodes", "2", "--max-episode-steps", "24", "--out", str(out)]
    main(argv)
    summary = json.loads((out / "summary.json").read_text())
    lines = _lines(out)
    assert [(x["mode"], x["episode"], x["seed"]) for x in lines] == [
        ("baseline", 0, 1000),
        ("fasa", 0, 1000),
        ("baseline", 1, 1001),
        ("fasa", 1, 1001),
    ]
    assert (summary["sampler"], summary["base_steps"], summary["policy_format"], summary["engine"]) == (
        "own",
        10,
        "python",
        "eager",
    )
    assert summary["modes"]["baseline"]["mean_steps"] == 10.0 and summary["modes"]["baseline"]["requests"] == 6
    fasa_steps = {s for x in lines if x["mode"] == "fasa" for s in x["steps"]}
    assert fasa_steps <= set(range(1, 11)) and len(fasa_steps) > 1
    assert all(x["env_steps"] == 24 for x in lines)  # no success: 3 chunks of 8 actions, every action executed
    run = json.loads((out / "run.json").read_text())
    assert run["policy"] == POLICY and run["policy_format"] == "python"

    # killed after three episodes: the rerun redoes the fourth alone, with the same actions
    (out / "episodes.jsonl").write_text("\n".join(json.dumps(x) for x in lines[:3]) + "\n")
    (out / "summary.json").unlink()
    main(argv)
    again = _lines(out)
    assert again[:3] == lines[:3] and len(again) == 4
    assert {k: again[3][k] for k in SAME} == {k: lines[3][k] for k in SAME}
    assert len(json.loads((out / "run.json").read_text())["resumes"]) == 1
