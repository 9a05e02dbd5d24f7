"""The `fasa loadtest` command: its arguments, and the run that drives simulated robots against a server (one it
starts with --serve, or --url's) at each --clients count, writing each count's report; heavy imports happen when
it runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError
from fasa.serve.client import api_key_or_env
from fasa.serve.protocol import DEFAULT_SHUTDOWN_GRACE_S

DEFAULT_RECORDING = "results/serve/episodes/PickCube-v1.npz"


def _default_recording() -> Path:
    from fasa.paths import checkout_root

    local = Path(DEFAULT_RECORDING)
    if local.is_file() or checkout_root() is None:
        return local
    return checkout_root() / DEFAULT_RECORDING


@dataclass(frozen=True)
class LoadtestArgs:
    """Drive N simulated robots against `fasa serve` and report requests per second, latency
    p50/p95/p99, errors and steps per request.

    Each robot is one connection replaying recorded demonstration episodes (observation windows and
    finger forces, `reset` at each episode's first request, `seed` as `fasa eval` seeds requests),
    episode after episode, until the duration is over. Against a running server (--url), or with
    --serve against one started for this run only (one configuration; an experiment file sweeps
    them: experiments/loadtest.toml). --summarize ROOT then tables every configuration under ROOT.
    """

    url: str | None = None
    """The server to drive; default ws://127.0.0.1:8000. Not with --serve."""
    clients: tuple[int, ...] = (1,)
    """Simulated robots (one connection each); several counts run one after the other, each its own report."""
    duration: float = 10.0
    """Seconds measured, after the warm-up."""
    warmup: float = 2.0
    """Seconds run first and not counted."""
    rate: float = 0.0
    """Requests per second per robot (a robot asks for a chunk every act_horizon control steps:
    20 Hz control / 8 = 2.5); 0 sends the next request as soon as the reply comes."""
    episodes: Path | None = None
    """A recording (`fasa loadtest-record`); default results/serve/episodes/PickCube-v1.npz."""
    api_key: str | None = None
    """Sent as `Authorization: Api-Key KEY`; default $FASA_API_KEY when set. With --serve the server asks for it
    (passed in its environment, not its command line)."""
    out: Path | None = None
    """FILE.json: write the one --clients count's report there (atomically). Any other path is a folder that gets
    clients-N.json per count, and a count whose file is already there is skipped (a killed run resumes)."""
    label: str | None = None
    """A name for this configuration, stored in the report."""
    seed: int = 0
    """Seeds the robots' start phases."""
    serve: bool = False
    """Start `fasa serve` for this run (the options below, on a free loopback port, its log in --out's folder as
    serve.log until it stops cleanly), drive it at each --clients count in turn, then stop it with SIGTERM."""
    policy: Path | None = None
    """With --serve: `fasa serve --policy`."""
    sampler: str | None = None
    """With --serve: `fasa serve --sampler` (default: the server's)."""
    base_steps: int | None = None
    """With --serve: `fasa serve --base-steps`."""
    mode: str | None = None
    """With --serve: `fasa serve --mode` (default: the server's, fasa)."""
    max_batch: int | None = None
    """With --serve: `fasa serve --max-batch` (1 turns batching off)."""
    engine: str | None = None
    """With --serve: `fasa serve --engine`."""
    threads: int | None = None
    """With --serve: `fasa serve --threads`."""
    device: str | None = None
    """With --serve: `fasa serve --device`."""
    serve_timeout: float = 600.0
    """With --serve: seconds the server may take to load, trace and warm up before GET /healthz must answer."""
    summarize: Path | None = None
    """Run nothing: write ROOT's table (summary.md, summary.json, latency_p95.png) from its */clients-N.json."""
    budget_ms: float = 200.0
    """With --summarize: the p95 latency a robot is served within."""

    def __post_init__(self) -> None:
        if any(n < 1 for n in self.clients) or self.duration <= 0 or self.warmup < 0 or self.rate < 0:
            raise UsageError(
                f"need --clients >= 1, --duration > 0, --warmup >= 0 and --rate >= 0, got "
                f"{' '.join(map(str, self.clients))}, {self.duration}, {self.warmup}, {self.rate}"
            )
        if len(set(self.clients)) != len(self.clients):
            raise UsageError(f"--clients names a count twice: {' '.join(map(str, self.clients))}")
        if self.summarize is not None and (self.serve or self.url is not None or self.out is not None):
            raise UsageError("--summarize ROOT runs nothing: not with --serve, --url or --out")
        if self.out is not None and self.out.suffix == ".json" and len(self.clients) > 1:
            raise UsageError(f"--out {self.out} holds one report: give a folder for several --clients counts")
        given = [name for name in SERVE_OPTIONS if getattr(self, name) is not None]
        if self.serve:
            if self.url is not None:
                raise UsageError("--serve starts its own server: not with --url")
            if self.policy is None:
                raise UsageError("--serve needs --policy (the checkpoint to serve)")
            if not self.serve_timeout > 0:
                raise UsageError(f"--serve-timeout must be > 0 seconds, got {self.serve_timeout}")
            from fasa.modes import parse_mode
            from fasa.sampling.options import check_options

            if self.mode is not None:
                parse_mode(self.mode)  # an unknown mode fails here, not after the server has loaded
            check_options(self.engine, self.device or "cpu")
        elif given:
            raise UsageError(f"--{given[0].replace('_', '-')} is an option of the server: only with --serve")
        elif self.url is not None and not self.url.startswith(("ws://", "wss://")):
            raise UsageError(f"--url must start with ws:// or wss://, got {self.url!r}")
        object.__setattr__(self, "api_key", api_key_or_env(self.api_key))

    def serve_argv(self) -> list[str]:
        """The `fasa serve` options of --serve (host and port are the load test's to choose)."""
        argv = []
        for name in SERVE_OPTIONS:
            value = getattr(self, name)
            if value is not None:
                argv += ["--" + name.replace("_", "-"), str(value)]
        return argv


SERVE_OPTIONS = ("policy", "sampler", "base_steps", "mode", "max_batch", "engine", "threads", "device")
"""LoadtestArgs' fields that --serve hands to `fasa serve` under the same names."""


def _redacted(argv: list[str]) -> list[str]:
    """The command line without the API key's value (reports are committed)."""
    out, hide = [], False
    for arg in argv:
        if hide:
            out.append("***")
            hide = False
        elif arg.startswith("--api-key="):
            out.append("--api-key=***")
        else:
            out.append(arg)
            hide = arg == "--api-key"
    return out


def _report_path(out: Path | None, clients: int) -> Path | None:
    if out is None or out.suffix == ".json":
        return out
    return out / f"clients-{clients}.json"


def loadtest(args: LoadtestArgs) -> dict:
    """Each --clients count's report (keyed by the count; counts skipped as already written are absent), or with
    --summarize the summary."""
    import asyncio
    import signal
    import sys
    import tempfile

    from fasa.io import write_json_atomic
    from fasa.provenance import cpu_model, machine
    from fasa.serve.loadtest import (
        format_report,
        load_episodes,
        run_loadtest,
        start_server,
        stop_server,
        summarize_results,
    )

    if args.summarize is not None:
        summary = summarize_results(args.summarize, args.budget_ms)
        print((Path(args.summarize) / "summary.md").read_text(), end="")
        return summary
    path = args.episodes or _default_recording()
    episodes, meta = load_episodes(path)
    resumable = args.out is not None and args.out.suffix != ".json"
    todo = []
    for clients in args.clients:
        target = _report_path(args.out, clients)
        if resumable and target.is_file():
            print(f"fasa loadtest: {target} is there, {clients} robots skipped", flush=True)
        else:
            todo.append(clients)
    if not todo:
        return {}
    server, previous, reports, clean = None, None, {}, False
    try:
        if args.serve:
            # a SIGTERM to the load test (a stopped sweep) stops its server too, through the finally below
            previous = signal.signal(signal.SIGTERM, lambda number, frame: sys.exit(143))
            if args.out is None:
                log = Path(tempfile.mkstemp(prefix="fasa-serve-", suffix=".log")[1])
            else:
                log = (args.out if resumable else args.out.parent) / "serve.log"
            print(f"fasa loadtest: starting fasa serve {' '.join(args.serve_argv())} (log {log})", flush=True)
            server = start_server(
                args.serve_argv(),
                log,
                timeout=args.serve_timeout,
                env={"FASA_API_KEY": args.api_key} if args.api_key else None,
            )
        url = server.url if server is not None else (args.url or "ws://127.0.0.1:8000")
        for clients in todo:
            if server is not None and not server.alive():
                raise server.failure(f"fasa serve exited {server.process.returncode} during the load test")
            report = asyncio.run(
                run_loadtest(
                    url,
                    episodes,
                    clients,
                    args.duration,
                    rate=args.rate,
                    warmup=args.warmup,
                    api_key=args.api_key,
                    seed=args.seed,
                )
            )
            if server is not None and not server.alive():  # this count's errors are the crash's: not a result
                raise server.failure(f"fasa serve exited {server.process.returncode} at {clients} robots")
            report = {
                "label": args.label,
                "command": "fasa loadtest " + " ".join(_redacted(sys.argv[2:])),
                "machine": f"{machine()}, {cpu_model()}",
                "recording": {"path": str(path), **{k: meta.get(k) for k in ("task", "episodes", "requests")}},
                **({"served_by": "fasa serve " + " ".join(args.serve_argv())} if server is not None else {}),
                **report,
            }
            print(format_report(report), flush=True)
            target = _report_path(args.out, clients)
            if target is not None:
                target.parent.mkdir(parents=True, exist_ok=True)
                write_json_atomic(target, report)
            reports[clients] = report
        clean = True
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if server is not None:
            code = stop_server(server, timeout=DEFAULT_SHUTDOWN_GRACE_S + 60)
            if clean and code == 0:
                server.log.unlink(missing_ok=True)
            elif clean:
                print(f"fasa loadtest: warning: fasa serve exited {code} when stopped; {server.tail()}", flush=True)
    return reports


__all__ = ["DEFAULT_RECORDING", "SERVE_OPTIONS", "LoadtestArgs", "loadtest"]
