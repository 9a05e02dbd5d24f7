"""`fasa eval --server ws://...`: the same paired ManiSkill3 episodes with every request sent to a running
`fasa serve` (a real websocket server in-process, the shipped PickCube checkpoint), equal to the in-process
run episode for episode; the summary holds the round trip beside the server's own timing."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets")
torch = pytest.importorskip("torch")

from fasa.errors import UsageError  # noqa: E402
from fasa.eval.evaluate import EvalArgs, evaluate  # noqa: E402
from fasa.serve.server import PolicyServer, ServerThread, load_service  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
# openpi-shaped clients hold their connection outside a with-block, which websockets 17 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

SAME = ("seed", "success", "env_steps", "steps", "s_min", "s_max", "motion_index", "delta_force", "force_norm")
"""What an episode line must repeat through the server (everything but timings)."""


@pytest.fixture(scope="module")
def server():
    torch.set_num_threads(1)
    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=8, warm_up=False)
    with ServerThread(PolicyServer(service, api_key="sesame")) as thread:
        yield thread
    service.close()


def _lines(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]


@pytest.mark.sim
def test_eval_through_a_server_repeats_the_in_process_episodes(maniskill, server, tmp_path):
    common = {"task": "PickCube-v1", "episodes": 2, "sampler": "ddim", "base_steps": 4, "max_episode_steps": 40}
    # the server's engine (load_service traces by default): the default eval engine is the fastest, maybe another
    local = evaluate(EvalArgs(modes=("fasa",), engine="traced", out=tmp_path / "local", **common))
    remote = evaluate(EvalArgs(server=server.url, api_key="sesame", out=tmp_path / "remote", **common))
    here, there = _lines(tmp_path / "local"), _lines(tmp_path / "remote")
    assert (
        [(x["mode"], x["episode"]) for x in there]
        == [(x["mode"], x["episode"]) for x in here]
        == [
            ("fasa", 0),
            ("fasa", 1),
        ]
    )
    for a, b in zip(here, there, strict=True):
        assert {key: a[key] for key in SAME} == {key: b[key] for key in SAME}
        assert len(b["server_infer_ms"]) == len(b["server_queue_ms"]) == len(b["steps"]) == len(b["latency_ms"])
        assert all(rt >= infer for rt, infer in zip(b["latency_ms"], b["server_infer_ms"], strict=True))
    assert len({s for line in here for s in line["steps"]}) > 1  # FASA did vary the steps
    assert remote["modes"]["fasa"]["mean_steps"] == local["modes"]["fasa"]["mean_steps"]
    timing = remote["server"]["timing_ms"]["fasa"]
    assert set(timing) == {"round_trip_ms", "infer_ms", "queue_ms"}
    assert timing["round_trip_ms"]["mean"] >= timing["infer_ms"]["mean"] > 0
    assert (
        remote["server"]["policy"] == "PickCube-v1" and remote["mode_configs"]["fasa"] == local["mode_configs"]["fasa"]
    )
    run = json.loads((tmp_path / "remote" / "run.json").read_text())
    assert run["through_server"] is True and run["policy"] == "PickCube-v1"
    assert run["modes"] == ["fasa"] and remote["server"]["mode"] == "fasa"  # --modes left out: the server's


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"modes": ("baseline",)}, "serves one mode, fasa"),
        ({"sampler": "dpm"}, "samples with ddim K=4"),
        ({"base_steps": 16}, "samples with ddim K=4"),
        ({"task": "PushCube-v1"}, "serves a policy for PickCube-v1, not PushCube-v1"),
        ({"api_key": "wrong"}, "cannot connect (InvalidStatus: server rejected WebSocket connection: HTTP 401)"),
        ({"backend": "ray"}, "--backend process"),
    ],
)
def test_eval_refuses_what_the_server_does_not_run(server, options, message):
    with pytest.raises(UsageError) as refused:
        EvalArgs(server=server.url, **({"api_key": "sesame"} | options)).resolve_server()
    assert message in str(refused.value) and "\n" not in str(refused.value)


def test_an_explicit_modes_list_is_not_taken_for_the_default(server):
    """`--modes baseline fasa` typed out was once taken for the default and silently replaced by the server's
    mode; now it is refused, while leaving --modes out runs (and records) the server's mode."""
    import tyro

    given = tyro.cli(EvalArgs, args=["--server", server.url, "--api-key", "sesame", "--modes", "baseline", "fasa"])
    with pytest.raises(UsageError, match="--modes baseline fasa: the server at .* serves one mode, fasa") as refused:
        given.resolve_server()
    assert "\n" not in str(refused.value)
    left_out = tyro.cli(EvalArgs, args=["--server", server.url, "--api-key", "sesame"])
    assert left_out.resolve_server()["mode"] == "fasa"
    assert left_out.modes == ("fasa",) and left_out.request()["modes"] == ["fasa"]
    assert (left_out.sampler, left_out.base_steps) == ("ddim", 4)


def test_reading_the_arguments_does_not_connect(server, monkeypatch):
    """EvalArgs is built while a command line is parsed (`fasa sweep --dry-run` parses its commands): it connects
    only when the run starts; the API key comes from $FASA_API_KEY through the one helper."""
    monkeypatch.setenv("FASA_API_KEY", "sesame")
    before = server.server.service._opened
    args = EvalArgs(server=server.url, modes=("fasa",))
    assert server.server.service._opened == before  # no connection yet
    assert args.api_key == "sesame" and args.served is None
    assert args.resolve_server()["policy"] == "PickCube-v1"
    assert server.server.service._opened == before + 1
    args.resolve_server()  # read once
    assert server.server.service._opened == before + 1


def test_a_worker_stops_with_one_line_when_the_server_stalls(server):
    """A worker once waited for ever (timeout=None) on a server that stopped answering: now its reply timeout
    raises ServerTimeout, one line naming the server and the wait."""
    import threading

    from fasa.eval.runner import WorkerSetup, remote_client
    from fasa.serve.client import ServerTimeout

    release = threading.Event()
    service = server.server.service
    stall = service.worker.submit(lambda: release.wait(30) and None)  # the batching thread holds here
    setup = WorkerSetup("PickCube-v1", "ddim", 4, "PickCube-v1", 1, False, server=server.url, api_key="sesame")
    client = remote_client(WorkerSetup(**{**setup.__dict__, "server_timeout": 0.5}))
    outcome: dict = {}

    def ask() -> None:
        try:
            client.infer({"state": np.zeros((2, 42), np.float32), "reset": True, "seed": 1})
        except Exception as error:
            outcome["error"] = error

    asker = threading.Thread(target=ask, daemon=True)
    asker.start()
    asker.join(10)
    release.set()
    stall.future.exception(timeout=30)  # the stalled job ends (its prepare returned no request)
    assert not asker.is_alive(), "the worker still waits on the stalled server"
    error = outcome["error"]
    expected = f"{server.url}: no reply within 0.5 s (the server is stalled or overloaded)"
    assert isinstance(error, ServerTimeout) and str(error) == expected
    client.close()


@pytest.mark.slow
def test_eval_without_a_server_there_says_so(tmp_path):
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    args = EvalArgs(server=f"ws://127.0.0.1:{port}")  # reading the arguments connects to nothing
    with pytest.raises(UsageError, match=f"--server ws://127.0.0.1:{port}: cannot connect"):
        evaluate(args)
    assert not (Path("runs/eval") / "PickCube-v1-None-None").exists()
