"""`fasa serve` end to end: a real websocket server on 127.0.0.1 (an OS-chosen port), the shipped
PickCube checkpoint, openpi's own client, bad input, batching across connections and a closed-loop
ManiSkill3 episode through the server against the same episode in-process."""

import http.client
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets")
torch = pytest.importorskip("torch")

from fasa.runtime import Encoding, FASARuntime  # noqa: E402
from fasa.serve.client import RemoteRuntime, ServerError, WebsocketClientPolicy  # noqa: E402
from fasa.serve.loadtest import load_episodes  # noqa: E402
from fasa.serve.protocol import packb, unpackb  # noqa: E402
from fasa.serve.server import PolicyServer, ServerThread, load_service  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
RECORDING = ROOT / "results" / "serve" / "episodes" / "PickCube-v1.npz"
TIMEOUT = 60
# openpi's client holds its connection outside a with-block, which websockets 17 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(scope="module")
def episodes():
    return load_episodes(RECORDING)[0]


@pytest.fixture(scope="module")
def served():
    """A FASA server (DDIM, K = 16, batching on) and a second, unbatched one with an API key."""
    torch.set_num_threads(1)
    service = load_service(str(POLICY), sampler="ddim", base_steps=16, mode="fasa", max_batch=32, warm_up=False)
    keyed = load_service(str(POLICY), sampler="ddim", base_steps=16, mode="fasa", max_batch=1, warm_up=False)
    with (
        ServerThread(PolicyServer(service)) as server,
        ServerThread(PolicyServer(keyed, api_key="sesame", max_message_bytes=4096)) as locked,
    ):
        yield server, locked
    service.close()
    keyed.close()


def _client(server, **kwargs) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(server.url, connect_timeout=TIMEOUT, timeout=TIMEOUT, **kwargs)


def _openpi(server, **kwargs):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy as OpenpiClient

    return OpenpiClient(server.url, **kwargs)


def _request(episode, i: int) -> dict:
    return {"state": episode.state[i], "force": episode.force[i], "reset": i == 0, "seed": 1000 * episode.seed + i}


def _in_process(service, episode, count: int) -> list:
    """The same requests through FASARuntime.act, with the same seeds: what the server must reproduce."""
    runtime = FASARuntime(service.policy, service.config)
    results = []
    for i in range(count):
        if i == 0:
            runtime.reset()
        generator = torch.Generator().manual_seed(1000 * episode.seed + i)
        results.append(runtime.act(episode.state[i], force=episode.force[i], generator=generator))
    return results


@pytest.mark.slow
def test_the_metadata_names_the_policy_and_its_shapes(served):
    server, _ = served
    meta = _openpi(server).get_server_metadata()
    assert meta["policy"] == "PickCube-v1" and meta["task"] == "PickCube-v1"
    assert meta["observation"] == {"state": {"shape": [2, 42], "dtype": "float32"}}
    assert meta["action_shape"] == [8, 4]
    assert (meta["base_steps"], meta["mode"], meta["sampler"]) == (16, "fasa", "ddim")


@pytest.mark.slow
def test_openpis_client_gets_bit_for_bit_the_in_process_actions(served, episodes):
    """openpi's own WebsocketClientPolicy, unchanged; a seeded request equals FASARuntime.act exactly."""
    server, _ = served
    service = server.server.service
    episode = episodes[0]
    client = _openpi(server)
    replies = [client.infer(_request(episode, i)) for i in range(len(episode))]
    expected = _in_process(service, episode, len(episode))
    for reply, want in zip(replies, expected, strict=True):
        assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (8, 4)
        assert np.array_equal(reply["actions"], want.actions)
        f = reply["fasa"]
        assert f["steps"] == want.steps and f["s_min"] == want.decision.s_min and f["s_max"] == want.decision.s_max
        assert f["motion_index"] == want.decision.motion_index and f["delta_force"] == want.decision.delta_force
        assert set(reply["server_timing"]) >= {"infer_ms", "queue_ms", "batch_mean", "batch_max"}
    assert len({r["fasa"]["steps"] for r in replies}) > 1  # FASA did vary the step count


def test_reset_restarts_the_connections_controller(served, episodes):
    server, _ = served
    episode = episodes[1]
    client = _client(server)
    first = [client.infer(_request(episode, i)) for i in range(3)]
    again = [client.infer(_request(episode, i)) for i in range(3)]  # request 0 carries reset=True again
    assert [r["fasa"]["request"] for r in again] == [0, 1, 2]
    for a, b in zip(first, again, strict=True):
        assert np.array_equal(a["actions"], b["actions"]) and a["fasa"] == b["fasa"]


def test_a_request_without_seed_names_the_seed_it_drew(served, episodes):
    server, _ = served
    client = _client(server)
    request = {"state": episodes[0].state[0], "reset": True}
    reply = client.infer(request)
    seeded = client.infer(request | {"seed": reply["fasa"]["seed"]})
    assert np.array_equal(reply["actions"], seeded["actions"])


@pytest.mark.slow
def test_connections_at_different_step_counts_are_batched_and_each_gets_its_own_actions(served, episodes):
    """Four robots at once, each in its own episode (so at its own step counts): every reply equals
    the in-process one within 1e-5, and replies show they were denoised in shared batches."""
    server, _ = served
    service = server.server.service
    chosen = episodes[:4]
    count = 4
    barrier = threading.Barrier(len(chosen))
    replies: dict[int, list] = {}

    def robot(k: int) -> None:
        client = _client(server)
        barrier.wait(TIMEOUT)
        replies[k] = [client.infer(_request(chosen[k], i)) for i in range(count)]
        client.close()

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(len(chosen))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TIMEOUT)
    assert sorted(replies) == list(range(len(chosen)))
    steps_in_batches = set()
    for k, episode in enumerate(chosen):
        for reply, want in zip(replies[k], _in_process(service, episode, count), strict=True):
            assert reply["fasa"]["steps"] == want.steps
            assert np.abs(reply["actions"] - want.actions).max() <= 1e-5
            if reply["server_timing"]["batch_max"] > 1:
                steps_in_batches.add(reply["fasa"]["steps"])
    assert len(steps_in_batches) > 1  # requests at different step counts did share denoiser calls


def test_max_batch_1_never_batches(served, episodes):
    _, locked = served
    replies = []

    def robot(k: int) -> None:
        client = _client(locked, api_key="sesame")
        replies.extend(client.infer(_request(episodes[k], i)) for i in range(2))

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TIMEOUT)
    assert len(replies) == 6 and all(r["server_timing"]["batch_max"] == 1 for r in replies)


def _raw(server, headers=None):
    from fasa.serve.client import connect

    ws = connect(server.url, compression=None, max_size=None, additional_headers=headers, open_timeout=TIMEOUT)
    meta = unpackb(ws.recv(timeout=TIMEOUT))
    return ws, meta


GOOD = {"state": np.zeros((2, 42), np.float32), "reset": True, "seed": 1}


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (b"\xc1\xff not msgpack", "not a msgpack message"),
        (packb([1, 2, 3]), "a request must be a msgpack map, got list"),
        (packb({"force": np.zeros(6)}), "missing key 'state'"),
        (packb(GOOD | {"prompt": "pick"}), "unexpected key 'prompt'"),
        (packb(GOOD | {"state": np.zeros((2, 41), np.float32)}), "state: expected a float32 array of shape [2, 42]"),
        (packb(GOOD | {"state": np.zeros((2, 42), np.float64)}), "got float64 array"),
        (packb(GOOD | {"state": np.full((2, 42), np.nan, np.float32)}), "state: holds nan"),
        (packb(GOOD | {"force": np.array([0, 0, np.inf, 0, 0, 0.0])}), "force: holds inf"),
        ("a text frame", "expected a binary msgpack message"),
    ],
)
@pytest.mark.slow
def test_bad_input_gets_a_one_line_error_and_the_connection_keeps_serving(served, payload, expected):
    server, _ = served
    ws, _ = _raw(server)
    ws.send(payload)
    reply = ws.recv(timeout=TIMEOUT)
    assert isinstance(reply, str) and expected in reply and "\n" not in reply
    ws.send(packb(GOOD))
    good = ws.recv(timeout=TIMEOUT)
    assert isinstance(good, bytes) and unpackb(good)["actions"].shape == (8, 4)
    ws.close()


def test_openpis_client_raises_the_servers_error_message(served):
    server, _ = served
    client = _openpi(server)
    with pytest.raises(RuntimeError, match="missing key 'state'"):
        client.infer({"observation/state": np.zeros(8)})
    assert client.infer(GOOD)["actions"].shape == (8, 4)
    with pytest.raises(ServerError, match="state: holds nan"):
        _client(server).infer(GOOD | {"state": np.full((2, 42), np.nan, np.float32)})


def test_an_oversized_message_closes_only_its_own_connection(served):
    from websockets.exceptions import ConnectionClosed

    _, locked = served  # max_message_bytes=4096
    headers = {"Authorization": "Api-Key sesame"}
    bystander, _ = _raw(locked, headers)
    ws, _ = _raw(locked, headers)
    ws.send(b"\0" * 5000)
    with pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=TIMEOUT)
    assert closed.value.rcvd.code == 1009  # message too big
    bystander.send(packb(GOOD))
    assert unpackb(bystander.recv(timeout=TIMEOUT))["actions"].shape == (8, 4)
    bystander.close()


def test_the_api_key_is_required_when_set(served):
    from websockets.exceptions import InvalidStatus

    _, locked = served
    with pytest.raises(InvalidStatus) as refused:
        _openpi(locked)
    assert refused.value.response.status_code == 401
    with pytest.raises(InvalidStatus):
        _openpi(locked, api_key="wrong")
    assert _openpi(locked, api_key="sesame").infer(GOOD)["actions"].shape == (8, 4)


def _get(server, path: str) -> tuple[int, str]:
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=TIMEOUT)
    connection.request("GET", path)
    response = connection.getresponse()
    return response.status, response.read().decode()


def test_healthz_answers_200_and_other_paths_404(served):
    server, locked = served
    assert _get(server, "/healthz") == (200, "OK\n")
    assert _get(locked, "/healthz")[0] == 200  # a health check needs no key
    assert _get(server, "/nope")[0] == 404


def _wait_for(condition, timeout=TIMEOUT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def test_a_client_that_disconnects_mid_request_frees_its_controller(served, episodes):
    server, _ = served
    service = server.server.service
    before = service.sessions
    ws, _ = _raw(server)
    assert _wait_for(lambda: service.sessions == before + 1)
    ws.send(packb(_request(episodes[0], 0)))
    ws.close()  # gone before the reply
    assert _wait_for(lambda: service.sessions == before)
    assert _wait_for(lambda: not service.batch.lanes and service.worker.pending() == 0)
    # the server goes on serving, and the next request is exactly what it would be anyway
    reply = _client(server).infer(_request(episodes[0], 0))
    assert np.array_equal(reply["actions"], _in_process(service, episodes[0], 1)[0].actions)


@pytest.mark.slow
def test_non_finite_actions_are_sampled_again_at_max_steps(episodes):
    """As FASARuntime.act: once more at max_steps from the same noise; twice bad is an error reply."""
    service = load_service(str(POLICY), sampler="ddim", base_steps=16, mode="fasa", max_batch=1, warm_up=False)
    real = service.batch.denoiser
    state = {"always": False}

    def flaky(x, t, cond):
        out = real(x, t, cond)
        short = any(lane.num_steps < 16 for lane in service.batch.lanes)
        return out * np.nan if state["always"] or short else out

    service.batch.denoiser = flaky
    try:
        with ServerThread(PolicyServer(service)) as server:
            client = _client(server)
            request = _request(episodes[0], 0)
            reply = client.infer(request)
            assert reply["fasa"]["decided_steps"] < 16  # FASA chose fewer steps ...
            assert reply["fasa"]["retried"] and reply["fasa"]["steps"] == 16  # ... which gave NaN: retried at 16
            encoding = service.policy.encode(request["state"])
            want = service.policy.generate(encoding, 16, torch.Generator().manual_seed(request["seed"]))
            assert np.array_equal(reply["actions"], want)
            state["always"] = True
            with pytest.raises(ServerError, match="non-finite actions") as failed:
                client.infer(_request(episodes[0], 1))
            assert re.fullmatch(
                r"request failed: FloatingPointError: request 1 since reset sampled non-finite actions at \d+ steps "
                r"and again at the retry with max_steps=16",
                failed.value.message,
            )
            state["always"] = False
            assert client.infer(_request(episodes[0], 0))["actions"].shape == (8, 4)
    finally:
        service.close()


class FlakyNumpyPolicy:
    """A policy without ``batching()``, sampling NaN at the step counts in ``bad``: fasa serve runs the whole of
    FASARuntime.act for it, one request at a time."""

    base_steps = 10

    def __init__(self):
        self.bad = set()

    def encode(self, observation):
        state = np.asarray(observation, dtype=np.float64).reshape(-1)
        return Encoding(condition=state, qpos=state[:3], qvel=state[3:6], vision=np.ones(4))

    def generate(self, encoding, num_steps, generator=None):
        if num_steps in self.bad:
            return np.full((4, 2), np.nan)
        return torch.randn(4, 2, generator=generator, dtype=torch.float64).numpy() + num_steps


def test_the_unbatched_path_retries_and_fails_as_the_runtime_does():
    """The reply of a policy without batching() is FASARuntime.act's: its actions, its retry at max_steps, every
    denoiser call counted, and its error text when the retry is bad too."""
    from fasa.config import FASAConfig
    from fasa.serve.service import PolicyService

    policy = FlakyNumpyPolicy()
    service = PolicyService(policy, FASAConfig(base_steps=10), name="flaky", mode="fasa", sampler="own")
    assert service.batch is None
    state = np.zeros((1, 6), np.float32)
    try:
        with ServerThread(PolicyServer(service)) as server:
            client = _client(server)
            policy.bad = {8}  # the first request decides 8 steps
            reply = client.infer({"state": state, "reset": True, "seed": 3})
            runtime = FASARuntime(policy, service.config)
            want = runtime.act(state, generator=torch.Generator().manual_seed(3))
            assert want.retried and np.array_equal(reply["actions"], want.actions.astype(np.float32))
            f, timing = reply["fasa"], reply["server_timing"]
            assert (f["decided_steps"], f["steps"], f["retried"], f["request"]) == (8, 10, True, 0)
            assert (timing["denoiser_calls"], timing["batch_max"]) == (8 + 10, 1)
            assert timing["denoise_ms"] >= 0 and timing["infer_ms"] >= timing["denoise_ms"]
            policy.bad = set(range(1, 11))
            with pytest.raises(ServerError) as failed:
                client.infer({"state": state, "seed": 4})
            with pytest.raises(FloatingPointError) as acted:
                runtime.act(state, generator=torch.Generator().manual_seed(4))
            assert failed.value.message == f"request failed: FloatingPointError: {acted.value}"
            assert str(acted.value).startswith("request 1 since reset sampled non-finite actions")
    finally:
        service.close()


def test_a_camera_policy_needs_its_frames():
    service = load_service(
        str(ROOT / "checkpoints" / "PickCube-v1-rgb64"), mode="baseline", base_steps=2, trace=False, warm_up=False
    )
    try:
        with ServerThread(PolicyServer(service)) as server:
            client = _client(server)
            assert client.get_server_metadata()["observation"]["rgb"] == {"shape": [2, 64, 64, 3], "dtype": "uint8"}
            with pytest.raises(ServerError, match="missing key 'rgb'"):
                client.infer({"state": np.zeros((2, 29), np.float32)})
            rgb = np.zeros((2, 64, 64, 3), np.uint8)
            reply = client.infer({"state": np.zeros((2, 29), np.float32), "rgb": rgb, "seed": 4})
            observation = {"state": np.zeros((2, 29), np.float32), "rgb": rgb}
            want = FASARuntime(service.policy, service.config).act(
                observation, generator=torch.Generator().manual_seed(4)
            )
            assert np.array_equal(reply["actions"], want.actions) and reply["fasa"]["steps"] == 2
    finally:
        service.close()


@pytest.mark.slow
def test_loadtest_drives_robots_and_writes_its_report(served, tmp_path):
    from fasa.cli import main

    server, _ = served
    out = tmp_path / "report.json"
    main(["loadtest", "--url", server.url, "--clients", "2", "--duration", "1.5", "--warmup", "0.3",
          "--episodes", str(RECORDING), "--out", str(out)])  # fmt: skip
    import json

    report = json.loads(out.read_text())
    assert report["clients"] == 2 and report["requests"] > 0 and report["errors"] == 0
    assert all(n > 0 for n in report["per_robot_requests"])
    assert report["latency_ms"]["p50"] > 0 and report["latency_ms"]["p99"] >= report["latency_ms"]["p50"]
    assert 2 <= report["steps_per_request"]["mean"] <= 16
    assert sum(report["steps_per_request"]["histogram"].values()) == report["requests"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["serve", "--policy", "/nonexistent/policy"], "no policy checkpoint"),
        (["serve", "--policy", str(POLICY), "--mode", "turbo"], "unknown mode 'turbo'"),
        (["serve", "--policy", str(POLICY), "--mode", "static-match"], "static-N instead"),
        (["serve", "--policy", str(POLICY), "--mode", "probe[min=4]"], "does not run the denoiser-consistency probe"),
        (["serve", "--policy", str(POLICY), "--max-batch", "0"], "--max-batch and --max-message-bytes must be >= 1"),
        (["serve", "--policy", str(POLICY), "--base-steps", "200"], "exceeds the policy's 100 train timesteps"),
        (["loadtest", "--clients", "0"], "need --clients >= 1"),
        (["loadtest", "--url", "http://x"], "--url must start with ws://"),
        (["loadtest", "--episodes", "/nonexistent.npz"], "no recording"),
    ],
)
def test_user_errors_are_one_line_and_exit_2(argv, message, capsys):
    from fasa.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: ") and message in err and len(err.splitlines()) == 1


def test_the_client_side_loads_no_torch():
    modules = "fasa.cli, fasa.serve.client, fasa.serve.serve_command, fasa.serve.loadtest_command, fasa.serve.loadtest"
    code = f"import sys\nimport {modules}\nprint('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT, check=True)
    assert done.stdout.strip() == "False"


@pytest.mark.sim
def test_closed_loop_episodes_through_the_server_equal_in_process_ones(maniskill):
    """ManiSkill3 PickCube episodes with the same seeds, in-process and through the server."""
    from fasa.envs.maniskill import make_env
    from fasa.eval.rollout import run_episode
    from fasa.policies.diffusion_policy import DiffusionPolicy

    torch.set_num_threads(1)
    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=8, warm_up=False)
    policy = DiffusionPolicy.load(POLICY)
    policy.use_sampler("ddim", 4)
    policy.trace_for_inference()
    env = make_env("PickCube-v1")
    try:
        with ServerThread(PolicyServer(service)) as server:
            remote = RemoteRuntime(_client(server))
            for seed in (1000, 1001):
                local = run_episode(FASARuntime(policy, service.config), env, seed)
                through = run_episode(remote, env, seed)
                assert (through.success, through.env_steps, through.steps) == (
                    local.success,
                    local.env_steps,
                    local.steps,
                )
                assert (through.s_min, through.s_max) == (local.s_min, local.s_max)
                assert through.motion_index == local.motion_index
                # the simulator went through the same states: the same contact forces at every request
                assert through.delta_force == local.delta_force and through.force_norm == local.force_norm
                assert len(set(local.steps)) > 1
                assert through.retries == local.retries == 0
    finally:
        env.close()
        service.close()
