"""`fasa serve` under hostile clients: connection limit, message assembly timeout, a bound on what all
connections buffer, and the Authorization header checked without a crash. Real websocket servers on
127.0.0.1 (in-process, and `fasa serve` as a subprocess whose memory is read from /proc), real clients
(websockets, openpi's WebsocketClientPolicy)."""

import asyncio
import logging
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets")
torch = pytest.importorskip("torch")

from websockets.exceptions import ConnectionClosed, InvalidStatus  # noqa: E402

from fasa.serve.client import connect  # noqa: E402
from fasa.serve.protocol import (  # noqa: E402
    DEFAULT_MAX_BUFFERED_BYTES,
    DEFAULT_MAX_CONNECTIONS,
    packb,
    unpackb,
)
from fasa.serve.server import PolicyServer, ServerThread, load_service  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
TIMEOUT = 60
GOOD = {"state": np.zeros((2, 42), np.float32), "reset": True, "seed": 1}
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(scope="module")
def service():
    torch.set_num_threads(1)
    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=1, warm_up=False)
    yield service
    service.close()


def _wait_for(condition, timeout=TIMEOUT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


def _open(url: str, headers=None):
    ws = connect(url, compression=None, max_size=None, additional_headers=headers, open_timeout=TIMEOUT)
    unpackb(ws.recv(timeout=TIMEOUT))  # the metadata
    return ws


def _served(ws) -> bool:
    ws.send(packb(GOOD))
    reply = ws.recv(timeout=TIMEOUT)
    return isinstance(reply, bytes) and unpackb(reply)["actions"].shape == (8, 4)


def test_connections_above_the_limit_get_503_logged_once(service, caplog):
    caplog.set_level(logging.INFO, logger="fasa.serve")
    with ServerThread(PolicyServer(service, max_connections=3)) as thread:
        held = [_open(thread.url) for _ in range(3)]
        for _ in range(4):
            with pytest.raises(InvalidStatus) as refused:
                _open(thread.url)
            assert refused.value.response.status_code == 503
            assert b"most connections (3)" in refused.value.response.body
        assert thread.server.refused == 4
        assert sum("refusing connections" in r.getMessage() for r in caplog.records) == 1
        import http.client

        health = http.client.HTTPConnection("127.0.0.1", thread.port, timeout=TIMEOUT)
        health.request("GET", "/healthz")
        assert health.getresponse().status == 200  # a full server still answers its health check
        held.pop().close()
        assert _wait_for(lambda: len(thread.server._admitted) == 2)
        again = _open(thread.url)  # a slot came free: the next robot is served
        assert _served(again)
        for ws in [*held, again]:
            ws.close()


@pytest.mark.slow
def test_fasas_client_waits_for_a_free_slot_within_its_connect_timeout(service):
    """A full server answers 503 (try again later): fasa's client (`fasa eval --server`'s) retries until its
    connect_timeout, so a robot started while every slot is taken is served once one comes free."""
    from fasa.serve.client import WebsocketClientPolicy

    with ServerThread(PolicyServer(service, max_connections=1)) as thread:
        held = _open(thread.url)
        started = time.monotonic()
        with pytest.raises(InvalidStatus) as refused:
            WebsocketClientPolicy(thread.url, connect_timeout=0.5)  # nothing comes free: it gives up
        assert refused.value.response.status_code == 503 and time.monotonic() - started >= 0.5
        threading.Timer(1.0, held.close).start()
        client = WebsocketClientPolicy(thread.url, connect_timeout=TIMEOUT, timeout=TIMEOUT)
        assert client.infer(GOOD)["actions"].shape == (8, 4)
        client.close()


def test_a_duplicate_authorization_header_gets_401_not_a_crash(service, caplog):
    caplog.set_level(logging.INFO)
    with ServerThread(PolicyServer(service, api_key="sesame")) as thread:
        for headers in (
            [("Authorization", "Api-Key sesame"), ("Authorization", "Api-Key sesame")],
            [("Authorization", "Api-Key sesame"), ("Authorization", "Api-Key wrong")],
            [("Authorization", "Bearer sesame")],
            [("Authorization", "Api-Key sesame2")],
        ):
            with pytest.raises(InvalidStatus) as refused:
                _open(thread.url, headers)
            assert refused.value.response.status_code == 401, headers
        assert _handshake_status(thread.port, [b"Authorization: Api-Key \xff\xfe"]) == 401  # bytes not UTF-8
        assert _handshake_status(thread.port, [b"Authorization: Api-Key sesame"] * 3) == 401
        assert _handshake_status(thread.port, [b"Authorization: api-key sesame"]) == 101
        # RFC 7235: the scheme is case-insensitive
        for scheme in ("Api-Key", "api-key", "API-KEY"):
            ws = _open(thread.url, {"Authorization": f"{scheme} sesame"})
            assert _served(ws)
            ws.close()
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]  # no traceback for a client's header
    refusals = [r.getMessage() for r in caplog.records if "missing or wrong API key" in r.getMessage()]
    assert refusals and all(line.startswith("refused a connection from 127.0.0.1:") for line in refusals)
    assert not [r for r in caplog.records if r.exc_info]


def _handshake_status(port: int, headers: list[bytes]) -> int:
    """The HTTP status a websocket handshake written by hand gets (headers a library would not send)."""
    with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) as raw:
        request = [
            b"GET / HTTP/1.1",
            f"Host: 127.0.0.1:{port}".encode(),
            b"Upgrade: websocket",
            b"Connection: Upgrade",
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
            b"Sec-WebSocket-Version: 13",
            *headers,
        ]
        raw.sendall(b"\r\n".join(request) + b"\r\n\r\n")
        status_line = raw.makefile("rb").readline()
    return int(status_line.split()[1])


async def _hold_fragments(url: str, chunks: int, chunk_bytes: int, hold: asyncio.Event) -> dict:
    """One attacker: a fragmented message that never ends (its pings answered by the library)."""
    from websockets.asyncio.client import connect as connect_async

    try:
        ws = await connect_async(url, compression=None, max_size=None, open_timeout=TIMEOUT)
    except InvalidStatus as error:
        return {"refused": error.response.status_code}
    await ws.recv()  # the metadata
    started = time.monotonic()
    progress = {"sent": 0}

    async def fragments():
        for _ in range(chunks):
            yield b"\0" * chunk_bytes
            progress["sent"] += 1
        await hold.wait()  # the message is finished only when the attack is over

    sender = asyncio.ensure_future(ws.send(fragments()))
    closed = asyncio.ensure_future(ws.wait_closed())
    over = asyncio.ensure_future(hold.wait())
    await asyncio.wait({closed, over}, timeout=TIMEOUT, return_when=asyncio.FIRST_COMPLETED)
    after = time.monotonic() - started
    code = ws.close_code if closed.done() else None  # None: still open when the attack ended
    over.cancel()
    sender.cancel()
    await ws.close()
    return {"code": code, "after_s": after, "sent": progress["sent"]}


@pytest.mark.slow
def test_an_unfinished_fragmented_message_is_closed_after_the_assembly_timeout(service):
    with ServerThread(PolicyServer(service, assembly_timeout=1.0)) as thread:
        bystander = _open(thread.url)

        async def attack():
            hold = asyncio.Event()
            outcome = await _hold_fragments(thread.url, 3, 1024, hold)
            hold.set()
            return outcome

        outcome = asyncio.run(attack())
        assert outcome["code"] == 1008 and outcome["sent"] == 3
        assert 1.0 <= outcome["after_s"] < 5.0
        assert _wait_for(lambda: thread.server.buffered == 0)
        assert _served(bystander)  # the other connection noticed nothing
        bystander.close()


@pytest.mark.slow
def test_a_frame_trickled_in_is_closed_after_the_assembly_timeout(service):
    """One frame announced at 100 kB of which only 1 kB arrives: it waits in websockets' reader, counted."""
    with ServerThread(PolicyServer(service, assembly_timeout=1.0)) as thread:
        ws = _open(thread.url)
        mask = b"\x01\x02\x03\x04"
        header = struct.pack("!BBQ", 0x82, 0x80 | 127, 100_000) + mask  # FIN, binary, masked, 64-bit length
        ws.socket.sendall(header + bytes(1000))
        assert _wait_for(lambda: thread.server.buffered >= 1000, 5)
        started = time.monotonic()
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=TIMEOUT)
        assert closed.value.rcvd.code == 1008 and "not finished within 1 s" in closed.value.rcvd.reason
        assert time.monotonic() - started < 5.0
        assert _wait_for(lambda: thread.server.buffered == 0)


def test_what_all_connections_buffer_is_bounded_and_a_good_client_is_served(service):
    bound = 256 << 10
    server = PolicyServer(service, max_buffered_bytes=bound, assembly_timeout=30.0)
    with ServerThread(server) as thread:

        async def attack():
            hold = asyncio.Event()
            attackers = [asyncio.ensure_future(_hold_fragments(thread.url, 10, 10 << 10, hold)) for _ in range(6)]
            # 6 x 100 KiB held against a 256 KiB bound: the largest holders are closed as the bound is crossed
            while sum(a.done() for a in attackers) < 4:
                await asyncio.sleep(0.02)
            assert server.peak_buffered <= bound
            good = await asyncio.to_thread(_served_by_openpi, thread.url)
            hold.set()
            return [await a for a in attackers], good

        outcomes, good = asyncio.run(attack())
        assert good
        codes = [o["code"] for o in outcomes]
        # over the bound the largest holder goes, until two whole 100 KiB messages fit under 256 KiB
        assert sorted(codes, key=str) == [1013] * 4 + [None] * 2
        assert server.peak_buffered <= bound
        assert _wait_for(lambda: server.buffered == 0)


def _served_by_openpi(url: str) -> bool:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(url)
    try:
        return client.infer(GOOD)["actions"].shape == (8, 4)
    finally:
        client._ws.close()


def _served_by_openpi_retrying(url: str, within: float) -> bool:
    """A well-behaved robot: a 503 (the server holds its most connections: try again later) is retried
    until ``within`` seconds are over; any other refusal fails at once."""
    deadline = time.monotonic() + within
    while True:
        try:
            return _served_by_openpi(url)
        except InvalidStatus as refused:
            if refused.response.status_code != 503 or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for process {pid}")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_serve(*options: str) -> tuple[subprocess.Popen, str, Path]:
    """`fasa serve` of the shipped PickCube policy as a subprocess: the process, its URL and its log file."""
    import tempfile

    log = Path(tempfile.mkdtemp(prefix="fasa-serve-")) / "stderr.log"
    port = _free_port()
    command = [sys.executable, "-m", "fasa.cli", "serve", "--policy", str(POLICY), "--port", str(port)]
    command += ["--sampler", "ddim", "--base-steps", "16"]  # as these tests were written: DDIM 16, not the own DDPM 100
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [*command, "--threads", "1", *options], stdout=subprocess.PIPE, stderr=log.open("w"), text=True, env=env
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if line.startswith("serving ws://"):
            threading.Thread(target=process.stdout.read, daemon=True).start()  # drain the rest
            return process, f"ws://127.0.0.1:{port}", log
        if not line and process.poll() is not None:
            break
    process.kill()
    raise AssertionError(f"fasa serve did not start: {log.read_text()[-2000:]}")


@pytest.mark.slow
def test_the_fragmented_message_attack_leaves_memory_bounded():
    """200 clients each send 960 KiB of a fragmented message they never finish, answering pings: at the
    default limits (64 connections, 32 MiB buffered) the server's RSS grows by no more than the buffer
    bound and some slack, every attacker is refused (503) or closed (1013 over the bound, 1008 once the
    message times out), and a well-behaved openpi client is served while the attack runs: the attackers
    may hold every slot when it arrives, so it retries on 503 as the reply asks; slots come free as the
    attackers over the bound are closed, at the latest when their messages time out."""
    timeout = 4.0
    process, url, log = start_serve("--max-batch", "1", "--assembly-timeout", str(timeout))
    sampling = threading.Event()
    try:
        assert _served_by_openpi(url)  # warm: the policy ran once before the baseline is read
        baseline = _rss_bytes(process.pid)
        peak = [baseline]

        def sample() -> None:
            while not sampling.is_set():
                peak[0] = max(peak[0], _rss_bytes(process.pid))
                time.sleep(0.01)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()

        async def attack():
            hold = asyncio.Event()
            attackers = [asyncio.ensure_future(_hold_fragments(url, 15, 64 << 10, hold)) for _ in range(200)]
            await asyncio.sleep(1.0)  # the attack under way: connections taken, fragments sent
            good = await asyncio.to_thread(_served_by_openpi_retrying, url, timeout + 10)
            outcomes = await asyncio.gather(*attackers)
            hold.set()
            return outcomes, good

        outcomes, good = asyncio.run(attack())
        sampling.set()
        sampler.join()
        assert good, "the well-behaved client was not served during the attack"
        grown = peak[0] - baseline
        assert grown <= DEFAULT_MAX_BUFFERED_BYTES + (32 << 20), f"the server grew by {grown / 2**20:.0f} MiB"
        refused = [o for o in outcomes if "refused" in o]
        closed = [o for o in outcomes if "code" in o]
        assert {o["refused"] for o in refused} == {503} and len(refused) >= 200 - 2 * DEFAULT_MAX_CONNECTIONS
        assert len(closed) >= DEFAULT_MAX_CONNECTIONS
        assert {o["code"] for o in closed} <= {1008, 1013} and 1008 in {o["code"] for o in closed}
        assert all(o["after_s"] < timeout + 10 for o in closed)
        assert process.poll() is None
        assert _served_by_openpi(url)  # and after the attack
        text = log.read_text()
        assert "Traceback" not in text and "refusing connections (503)" in text
    finally:
        sampling.set()  # the sampler stops reading /proc before the process goes
        process.terminate()
        process.wait(TIMEOUT)


@pytest.mark.slow
def test_idle_connections_are_closed_so_they_cannot_hold_every_slot(service, caplog):
    """Silent sockets without an API key once held every slot for ever (503 to each robot after them): now each
    closes with 1008 after --idle-timeout, in one log line, while a robot that keeps asking stays connected."""
    caplog.set_level(logging.INFO, logger="fasa.serve")
    with ServerThread(PolicyServer(service, max_connections=2, idle_timeout=1.0)) as thread:
        robot, silent = _open(thread.url), _open(thread.url)
        with pytest.raises(InvalidStatus):  # both slots taken
            _open(thread.url)
        started = time.monotonic()
        while time.monotonic() - started < 2.5:  # the robot asks every 0.2 s, well past the timeout
            assert _served(robot)
            time.sleep(0.2)
        with pytest.raises(ConnectionClosed) as closed:
            silent.recv(timeout=TIMEOUT)
        assert closed.value.rcvd.code == 1008 and "--idle-timeout 1 s" in closed.value.rcvd.reason
        newcomer = _open(thread.url)  # the silent one's slot came free
        assert _served(newcomer) and _served(robot)
        for ws in (robot, newcomer):
            ws.close()
        assert _wait_for(lambda: not thread.server._connections)
    idle = [r.getMessage() for r in caplog.records if "--idle-timeout" in r.getMessage()]
    assert len(idle) == 1 and "closed, code 1008" in idle[0], idle  # one line, for the silent one only
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.mark.slow
def test_a_handshake_flood_holds_a_bounded_number_of_sockets_and_a_robot_gets_in(service, caplog):
    """TCP connections that never send their HTTP request once lived websockets' 10 s open timeout each, beyond
    any limit (a flood ran the process out of file handles): at most --max-connections of them wait now, the
    one waiting longest dropped for each new one, logged once; a robot's handshake still succeeds."""
    caplog.set_level(logging.INFO)
    flood = 40
    with ServerThread(PolicyServer(service, max_connections=4)) as thread:
        raws = [socket.create_connection(("127.0.0.1", thread.port), timeout=TIMEOUT) for _ in range(flood)]
        # what the server holds of the flood (before: all 40, each for websockets' 10 s open timeout)
        # both at once: the first four accepted also read as four held before the rest of the flood arrives
        held = lambda: len(thread.server._connections) == 4 and thread.server.dropped_handshakes == flood - 4  # noqa: E731
        assert _wait_for(held, timeout=5), (len(thread.server._connections), thread.server.dropped_handshakes)
        dropped = 0
        for raw in raws:
            raw.settimeout(0.05)
            try:
                dropped += raw.recv(1) == b""
            except ConnectionResetError:
                dropped += 1
            except TimeoutError:
                pass  # still waiting: one of the newest four
        assert dropped == flood - 4
        from fasa.serve.client import WebsocketClientPolicy

        client = WebsocketClientPolicy(thread.url, connect_timeout=TIMEOUT, timeout=TIMEOUT)
        assert client.infer(GOOD)["actions"].shape == (8, 4)
        client.close()
        for raw in raws:
            raw.close()
    lines = [r.getMessage() for r in caplog.records if "dropping handshakes" in r.getMessage()]
    assert len(lines) == 1, lines
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.mark.slow
def test_out_of_file_handles_is_one_log_line_not_a_traceback_a_second():
    """A process out of file handles once had asyncio log an ERROR with a traceback at every accept retry (each
    second): now one line names it, with a count, and the failures go on being counted."""
    import textwrap

    script = textwrap.dedent(
        f"""
        import logging, os, resource, sys
        import torch
        from fasa.serve.server import PolicyServer, ServerThread, load_service

        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s %(message)s")
        torch.set_num_threads(1)
        service = load_service({str(POLICY)!r}, sampler="ddim", base_steps=4, mode="fasa", max_batch=1,
                               warm_up=False)
        with ServerThread(PolicyServer(service)) as thread:
            hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
            resource.setrlimit(resource.RLIMIT_NOFILE, (len(os.listdir("/proc/self/fd")) + 1, hard))
            print(thread.port, flush=True)
            sys.stdin.readline()  # the test's connections waited in the backlog for a few accept retries
            errors = getattr(thread.server, "accept_errors", None)
            print("failed accepts", errors.total if errors is not None else -1, flush=True)
        service.close()
        """
    )
    process = subprocess.Popen(
        [sys.executable, "-c", script],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        port = int(process.stdout.readline())
        raws = [socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) for _ in range(20)]
        time.sleep(3.5)
        out, err = process.communicate("\n", timeout=TIMEOUT)
        for raw in raws:
            raw.close()
    finally:
        if process.poll() is None:
            process.kill()
    lines = [line for line in err.splitlines() if "accept" in line]
    assert len(lines) == 1 and "cannot accept connections: OSError" in lines[0], err
    assert "Traceback" not in err, err
    assert int(out.split("failed accepts")[1]) >= 2, (out, err)  # asyncio retried, and failed, more than once
