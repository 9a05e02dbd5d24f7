"""One configuration's `fasa serve` as a child process of the load test (``fasa loadtest --serve``).

So that an experiment file can name a whole load-test sweep as data: a server per configuration, on a free
loopback port, stopped with SIGTERM as a deployment stops it, and its log kept where it failed.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError

_SERVING = re.compile(r"^serving (ws://[^/\s]+)/", re.MULTILINE)
"""The line `fasa serve` prints once it listens (with --port 0 the only place the port is told)."""


@dataclass
class ServerProcess:
    """A `fasa serve` child process, its log, and the URL it listens on once it has said so."""

    process: subprocess.Popen
    log: Path
    url: str | None = None

    def alive(self) -> bool:
        return self.process.poll() is None

    def tail(self, lines: int = 4) -> str:
        """The log's last non-empty lines, joined by `` | `` (an error stays one line)."""
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join([line.strip() for line in text.splitlines() if line.strip()][-lines:])

    def failure(self, what: str) -> UsageError:
        """``what`` happened, with where the log is and how it ends."""
        return UsageError(f"{what} ({self.log}: {self.tail() or 'empty'})")


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it when its parent dies (Linux), so a killed load test
    leaves no server behind holding the cores of the next one."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _healthy(url: str) -> bool:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(url.replace("ws://", "http://", 1) + "/healthz", timeout=2) as reply:
            return reply.status == 200
    except (OSError, urllib.error.URLError):
        return False


def start_server(
    serve_argv: list[str], log: Path, *, timeout: float = 600.0, env: dict[str, str] | None = None
) -> ServerProcess:
    """Start ``fasa serve SERVE_ARGV`` on a free loopback port (--port 0), its output into ``log``, and
    return once GET /healthz answers 200.

    The port is the one the server prints, not one probed here first, so that two load tests at once
    cannot race for it. A server that exits first, or is not ready within ``timeout`` seconds, is a
    UsageError ending in the log's last lines (the log is kept).
    """
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "fasa", "serve", *serve_argv, "--host", "127.0.0.1", "--port", "0"]
    with open(log, "wb") as handle:
        process = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=handle,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"},
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,  # noqa: PLW1509
        )
    server = ServerProcess(process, log)
    deadline = time.monotonic() + timeout
    try:
        while True:
            if server.url is None:
                found = _SERVING.search(log.read_text(errors="replace"))
                server.url = found.group(1) if found else None
            if server.url is not None and _healthy(server.url):
                return server
            if not server.alive():
                raise server.failure(f"fasa serve exited {process.returncode} before it was ready")
            if time.monotonic() > deadline:
                raise server.failure(f"fasa serve was not ready after {timeout:g} s")
            time.sleep(0.2)
    except BaseException:
        stop_server(server)
        raise


def stop_server(server: ServerProcess, timeout: float = 60.0) -> int:
    """SIGTERM (the server drains its requests and exits 0), SIGKILL after ``timeout`` seconds; the exit code."""
    if server.alive():
        server.process.send_signal(signal.SIGTERM)
        try:
            server.process.wait(timeout)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()
    return server.process.returncode


__all__ = ["ServerProcess", "start_server", "stop_server"]
