"""`fasa serve` as an orchestrator runs it: SIGTERM with requests in flight (close 1001, exit 0), a signal
during start-up (one line), the warning for a non-loopback bind without a key, --api-key-file, /healthz
when the batching worker is gone, and one log line per connection and per error. `fasa serve` runs as a
subprocess of the shipped PickCube checkpoint where a signal or the process's output is tested."""

import asyncio
import http.client
import logging
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("websockets")
torch = pytest.importorskip("torch")

from test_serve_limits import GOOD, POLICY, TIMEOUT, _open, _served, start_serve  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402

from fasa.serve.protocol import packb, unpackb  # noqa: E402
from fasa.serve.serve_command import ServeArgs, exposure_warning  # noqa: E402
from fasa.serve.server import PolicyServer, ServerThread, load_service  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.mark.slow
@pytest.mark.parametrize(("name", "grace"), [("SIGTERM", "20"), ("SIGINT", "20"), ("SIGTERM", "0")])
def test_a_signal_finishes_the_requests_in_flight_closes_with_1001_and_exits_0(name, grace):
    """What `docker stop` and Kubernetes do: SIGTERM (or Ctrl-C, the same path) while three robots wait
    for slow (DDPM, 100-step) chunks and a fourth is idle. Within the grace period every chunk in flight
    still arrives, then every connection gets 1001; with no grace the requests are cancelled instead."""
    process, url, log = start_serve(
        "--host", "0.0.0.0", "--sampler", "ddpm", "--base-steps", "100", "--mode", "baseline", "--max-batch", "4",
        "--grace", grace,
    )  # fmt: skip
    try:
        url = url.replace("0.0.0.0", "127.0.0.1")
        robots = [_open(url) for _ in range(4)]
        assert _served(robots[0])  # warm
        outcomes: dict[int, list] = {}

        def robot(k: int) -> None:
            ws = robots[k]
            got = []
            if k < 3:
                ws.send(packb(GOOD | {"seed": k}))
            try:
                while True:
                    message = ws.recv(timeout=TIMEOUT)
                    got.append(unpackb(message)["actions"].shape if isinstance(message, bytes) else message)
            except ConnectionClosed as closed:
                got.append(closed.rcvd.code if closed.rcvd else None)
            outcomes[k] = got

        threads = [threading.Thread(target=robot, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        time.sleep(0.3)  # the three requests are being denoised (100 steps take far longer)
        sent = time.monotonic()
        process.send_signal(getattr(signal, name))
        for t in threads:
            t.join(TIMEOUT)
        assert process.wait(TIMEOUT) == 0
        # the grace is generous because three batched 100-step chunks take seconds on a loaded 2-core machine
        assert time.monotonic() - sent < int(grace) + 10
        reply = [(8, 4)] if grace != "0" else []  # finished within the grace period, or cancelled
        assert outcomes == {0: [*reply, 1001], 1: [*reply, 1001], 2: [*reply, 1001], 3: [1001]}
        text = log.read_text()
        assert f"received {name}" in text and "3 requests in flight" in text
        assert ("3 requests still in flight are cancelled" in text) == (grace == "0")
        assert "connections closed with 1001" in text and "Traceback" not in text
        # the bind reaches beyond this machine and no key was set: the operator was warned
        assert "serving on every interface without an API key" in text
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(TIMEOUT)


@pytest.mark.parametrize(("name", "status"), [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_while_loading_exits_with_one_line(name, status):
    command = [sys.executable, "-m", "fasa.cli", "serve", "--policy", str(POLICY), "--port", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stdout.readline().startswith("fasa serve: loading")
    process.send_signal(getattr(signal, name))
    out, err = process.communicate(timeout=TIMEOUT)
    assert process.returncode == status
    assert err.strip() == f"fasa serve: stopped by {name} while loading the policy; nothing was served"
    assert "serving" not in out


@pytest.mark.parametrize(
    ("host", "key", "warned"),
    [
        ("127.0.0.1", None, False),
        ("::1", None, False),
        ("localhost", None, False),
        ("0.0.0.0", None, True),
        ("::", None, True),
        ("192.168.1.20", None, True),
        ("0.0.0.0", "sesame", False),
    ],
)
def test_a_bind_beyond_loopback_without_a_key_is_warned(host, key, warned):
    warning = exposure_warning(host, key)
    assert (warning is not None) == warned
    if warned:
        assert "without an API key" in warning and "\n" not in warning


def test_the_api_key_can_come_from_a_file(tmp_path, capsys):
    from fasa.cli import main

    key = tmp_path / "key"
    key.write_text("sesame\n")
    assert ServeArgs(policy=POLICY, api_key_file=key).api_key == "sesame"
    windows = tmp_path / "windows"
    windows.write_bytes("\ufeffsesame\r\n".encode())  # a byte order mark and CRLF, as Notepad saves it
    assert ServeArgs(policy=POLICY, api_key_file=windows).api_key == "sesame"
    (tmp_path / "empty").write_text("\n")
    for argv, message in [
        (["--api-key-file", str(tmp_path / "empty")], "holds no key"),
        (["--api-key-file", str(tmp_path / "missing")], "cannot read it"),
        (["--api-key-file", str(key), "--api-key", "other"], "give the API key once"),
        # an empty key would admit a bare `Authorization: Api-Key`; a padded one could never match
        (["--api-key", ""], "must be a non-empty key"),
        (["--api-key", "sesame "], "without surrounding whitespace"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main(["serve", "--policy", str(POLICY), *argv])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1


def test_a_buffer_bound_below_two_messages_is_refused():
    """A robot's largest request, arriving, counts against --max-buffered-bytes: a bound below two of them
    would close that robot with 1013 ("try again later") every time, so it is refused up front."""
    from fasa.errors import UsageError

    with pytest.raises(UsageError) as refused:
        ServeArgs(policy=POLICY, max_message_bytes=64 << 20)  # over the 32 MiB default bound
    text = str(refused.value)
    assert "--max-buffered-bytes 33554432 must be at least twice --max-message-bytes 67108864" in text
    assert "\n" not in text
    args = ServeArgs(policy=POLICY, max_message_bytes=64 << 20, max_buffered_bytes=128 << 20)
    assert args.max_buffered_bytes == 2 * args.max_message_bytes


def _health(port: int) -> tuple[int, str]:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
    connection.request("GET", "/healthz")
    response = connection.getresponse()
    return response.status, response.read().decode()


def test_healthz_reports_unhealthy_once_the_batching_worker_is_gone():
    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=1, warm_up=False)
    try:
        with ServerThread(PolicyServer(service)) as thread:
            ws = _open(thread.url)
            assert _health(thread.port) == (200, "OK\n") and _served(ws)
            service.worker.close()  # the thread that runs every encoder and denoiser call ends
            assert not service.worker.alive
            status, text = _health(thread.port)
            assert status == 503 and "batching worker has stopped" in text
            ws.send(packb(GOOD))
            reply = ws.recv(timeout=TIMEOUT)
            assert isinstance(reply, str) and "batching worker has stopped" in reply
            ws.close()
    finally:
        service.close()


def test_one_log_line_per_connection_and_per_error_and_no_traceback(caplog):
    caplog.set_level(logging.INFO, logger="fasa.serve")
    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=1, warm_up=False)
    try:
        with ServerThread(PolicyServer(service)) as thread:
            ws = _open(thread.url)
            huge = np.full((2, 42), 3e38, np.float32)  # finite, far outside what the normalizer represents
            ws.send(packb(GOOD | {"state": huge}))
            refused = ws.recv(timeout=TIMEOUT)
            assert refused.startswith("state: holds 3e+38 at index [0, 0], outside [")
            ws.send(b"\xc1")
            assert ws.recv(timeout=TIMEOUT) == "not a msgpack message: byte 0xc1 at offset 0 starts no msgpack type"
            assert _served(ws)
            ws.close()
            assert _wait_closed_logged(caplog)
    finally:
        service.close()
    lines = [r.getMessage() for r in caplog.records if r.name == "fasa.serve"]
    assert not [r for r in caplog.records if r.exc_info] and all("\n" not in line for line in lines)
    number = lines[0].split()[1]
    assert lines[0].startswith(f"connection {number} from 127.0.0.1:") and lines[0].endswith("opened")
    assert lines[1].startswith(f"connection {number}: refused a request: state: holds 3e+38")
    assert lines[2] == f"connection {number}: refused a request: not a msgpack message: byte 0xc1 at offset 0 " + (
        "starts no msgpack type"
    )
    assert lines[3] == f"connection {number} closed, code 1000, after 1 requests"
    assert len(lines) == 4


def _wait_closed_logged(caplog, timeout: float = TIMEOUT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any("closed, code" in r.getMessage() for r in caplog.records):
            return True
        time.sleep(0.02)
    return False


def test_the_bounds_keep_the_shipped_policys_actions_finite():
    """A state at the edge of the accepted range still gives finite actions (the bound is not too wide)."""
    from fasa.serve.server import request_spec

    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="baseline", max_batch=1, warm_up=False)
    try:
        low, high = request_spec(service.policy).bounds["state"]
        for edge in (low, high):
            state = np.tile(edge, (2, 1))
            actions = service.policy.generate(service.policy.encode(state), 4, torch.Generator().manual_seed(0))
            assert np.isfinite(actions).all()
    finally:
        service.close()


def test_shutdown_drops_a_client_silent_to_the_close_frame_and_a_handshake_still_arriving():
    """A client that never answers the 1001 close frame, and one whose handshake never ends, would each
    hold the exit for websockets' 10 s timeouts (past `docker stop`'s kill); both are dropped after
    SHUTDOWN_CLOSE_S, and the silent one still received the 1001 close frame."""
    from fasa.serve.protocol import SHUTDOWN_CLOSE_S

    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=1, warm_up=False)

    async def main() -> tuple[float, bytes]:
        server = PolicyServer(service)
        async with server.running("127.0.0.1", 0) as ws_server:
            port = ws_server.sockets[0].getsockname()[1]
            silent_in, silent_out = await asyncio.open_connection("127.0.0.1", port)
            silent_out.write(
                b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
            )
            assert (await silent_in.readuntil(b"\r\n\r\n")).startswith(b"HTTP/1.1 101")
            _, half_out = await asyncio.open_connection("127.0.0.1", port)
            half_out.write(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # and nothing more
            await asyncio.sleep(0.2)
            started = time.monotonic()
            await asyncio.wait_for(server.shutdown(ws_server, grace=0), TIMEOUT)
            took = time.monotonic() - started
            received = await asyncio.wait_for(silent_in.read(), TIMEOUT)  # up to the dropped connection's end
            half_out.close()
            silent_out.close()
        return took, received

    try:
        took, received = asyncio.run(main())
    finally:
        service.close()
    assert SHUTDOWN_CLOSE_S <= took < SHUTDOWN_CLOSE_S + 4, took
    assert b"\x03\xe9the server is shutting down" in received  # the close frame: code 1001 and its reason


def test_idle_timeout_default_refusal_and_one_api_key_helper(monkeypatch):
    """--idle-timeout defaults to 120 s and must be > 0 (one line); serve, loadtest and eval --server read
    $FASA_API_KEY through one helper (an empty variable is no key), a key given wins."""
    from fasa.errors import UsageError
    from fasa.eval.evaluate import EvalArgs
    from fasa.serve.client import api_key_or_env
    from fasa.serve.loadtest_command import LoadtestArgs
    from fasa.serve.protocol import DEFAULT_IDLE_TIMEOUT_S

    assert ServeArgs(policy=POLICY).idle_timeout == DEFAULT_IDLE_TIMEOUT_S == 120.0
    with pytest.raises(UsageError, match=r"^--idle-timeout must be > 0 seconds, got 0\.0$"):
        ServeArgs(policy=POLICY, idle_timeout=0.0)
    monkeypatch.setenv("FASA_API_KEY", "")
    assert api_key_or_env(None) is None and ServeArgs(policy=POLICY).api_key is None
    monkeypatch.setenv("FASA_API_KEY", "sesame")
    assert api_key_or_env("given") == "given"
    assert ServeArgs(policy=POLICY).api_key == LoadtestArgs().api_key == "sesame"
    assert EvalArgs(server="ws://127.0.0.1:9").api_key == "sesame"  # read without connecting
    assert EvalArgs(server="ws://127.0.0.1:9", api_key="mine").api_key == "mine"


def test_the_open_file_limit_is_raised_to_what_the_limits_need():
    """A handshake flood once met the process's open-file limit (1024 is common) before any of fasa's limits, and
    asyncio logged an error per accept retry: fasa serve raises its soft limit to what --max-connections open
    connections and their handshakes need, and warns in one line when the hard limit is lower."""
    script = (
        "import resource\n"
        "from fasa.serve.serve_command import file_handles_for\n"
        "from fasa.serve.limits import HANDSHAKE_BURST\n"
        "soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)\n"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (100, hard))\n"
        "assert file_handles_for(64) is None\n"
        "assert resource.getrlimit(resource.RLIMIT_NOFILE)[0] == (1 + HANDSHAKE_BURST) * 64 + 64\n"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (100, 200))\n"
        "warning = file_handles_for(64)\n"
        "assert resource.getrlimit(resource.RLIMIT_NOFILE)[0] == 200\n"
        "assert 'the open-file limit is 200' in warning and '\\n' not in warning, warning\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
