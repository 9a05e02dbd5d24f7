"""The `fasa serve` command: its arguments (checked before anything loads) and the run that loads the policy and
serves it until SIGTERM or SIGINT; heavy imports happen when it runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError
from fasa.serve.client import api_key_or_env
from fasa.serve.protocol import (
    DEFAULT_ASSEMBLY_TIMEOUT_S,
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_BUFFERED_BYTES,
    DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_SHUTDOWN_GRACE_S,
)


@dataclass(frozen=True)
class ServeArgs:
    """Serve a policy checkpoint over an openpi-compatible websocket (ws://HOST:PORT/), with a FASA
    controller per connection and continuous batching of requests at different step counts.

    Each connection is one robot: on connect it receives a msgpack metadata map (policy, observation
    keys with shapes and dtypes, action_shape, base_steps, mode, sampler); each request is a msgpack
    map of the observation keys (state float32 [obs_horizon, D]; rgb uint8 as well for a camera
    policy), optionally force (float [6], newtons), reset (true at an episode's first request) and
    seed (int: the request's sampler noise, for reproducible replies). The reply holds actions
    (float32 [act_horizon, A]), fasa (steps, fallback, s_min, s_max, alpha, motion_index,
    delta_vision, delta_force, ...) and server_timing (infer_ms, queue_ms, batch_mean, ...). A bad
    request is answered with a one-line text frame and the connection stays open. GET /healthz
    answers 200. openpi's WebsocketClientPolicy talks to it unchanged.
    """

    policy: Path
    """Checkpoint folder (model.safetensors + config.json), e.g. checkpoints/PickCube-v1; with --policy-format python,
    MODULE:FACTORY or path/to/file.py:FACTORY."""
    policy_format: str = "fasa"
    """fasa: a checkpoint of this project. python: your own FASAPolicy, made by FACTORY() (no arguments); served on its
    own sampler and K unless it has use_sampler, batched where it has batching(), else one request at a time."""
    sampler: str | None = None
    """ddim, ddpm, dpm (DPM-Solver++) or euler (a flow policy's); default as `fasa eval` (fasa.policies.loading's
    one rule): --schedule's, else the policy's own (the shipped U-Net's: ddpm, the DiT's: dpm). Once ddim for
    every policy whose objective takes it: pass --sampler ddim for that."""
    base_steps: int | None = None
    """K of the baseline; default as `fasa eval`: --schedule's K with its sampler, else the policy's own K with its
    own sampler (the U-Net's 100 DDPM steps), else 100 for ddpm and 16 for the others (--sampler ddim: 16)."""
    mode: str = "fasa"
    """An evaluation mode, as `fasa eval --modes` names them: baseline, fasa, fasa-plus,
    fasa-force-free, range-only, step-only, static-N, or an adaptive one with options in brackets."""
    schedule: Path | None = None
    """A schedule.json of `fasa tune` (confirmed on fresh seeds, as every committed results/tune/*/schedule.json
    is): serve it (mode schedule:PATH) on its own sampler and K by default (as --mode schedule:PATH); one tuned for
    other weights than --policy's is refused unless --force, and one never confirmed is served with a warning."""
    force: bool = False
    """Serve a --schedule tuned for other weights."""
    host: str = "127.0.0.1"
    """Interface to bind; loopback by default (0.0.0.0 serves every interface)."""
    port: int = 8000
    api_key: str | None = None
    """Refuse a connection without the header `Authorization: Api-Key KEY` (what openpi's client
    sends). Default: $FASA_API_KEY when set, else no key. A key here is visible in `ps`: prefer
    --api-key-file or the variable."""
    api_key_file: Path | None = None
    """Read the API key from this file (its first line, surrounding whitespace dropped)."""
    max_batch: int = 32
    """Most samples denoised in one batched call; 1 turns batching off (one request at a time)."""
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    """Largest request read (1 MiB); a bigger one closes its connection with code 1009."""
    max_connections: int = DEFAULT_MAX_CONNECTIONS
    """Connections held at most (one per robot); a handshake above it is answered HTTP 503. As many TCP
    connections again may wait to send their HTTP request; one more drops the one waiting longest."""
    idle_timeout: float = DEFAULT_IDLE_TIMEOUT_S
    """Seconds a connection may send no request (one being answered does not count; a robot asks several
    times a second); then it is closed with code 1008, so silent sockets cannot hold every slot."""
    assembly_timeout: float = DEFAULT_ASSEMBLY_TIMEOUT_S
    """Seconds a message may take from its first byte to its last; after that its connection is closed
    with code 1008."""
    max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES
    """What all connections together may hold of messages not read yet (32 MiB); above it the connection
    holding the most is closed with code 1013 (try again later)."""
    grace: float = DEFAULT_SHUTDOWN_GRACE_S
    """Seconds requests in flight get to finish after SIGTERM or SIGINT, before every connection is
    closed with code 1001 (going away) and the server exits 0."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""
    trace: bool = True
    """Denoise through a traced, frozen U-Net (same actions, faster on a CPU)."""
    engine: str | None = None
    """What computes the batched denoiser calls (fasa.sampling.engines): eager, traced, onnxruntime, openvino, or
    auto (per batch size the fastest, measured during the warm-up and kept in the cache beside the exported graph).
    Default: auto for a fasa checkpoint on the CPU, traced for a Python policy, eager with --no-trace."""
    device: str = "cpu"
    """Where torch samples: cpu, or cuda (the policy on the GPU; ONNX Runtime's CUDA provider with --engine
    onnxruntime where onnxruntime-gpu is installed). Without a GPU, cuda is a one-line error."""

    def __post_init__(self) -> None:
        from fasa.sampling.options import check_options

        check_options(self.engine, self.device)
        if self.engine not in (None, "eager") and not self.trace:
            raise UsageError(f"--no-trace and --engine {self.engine} disagree: give one of them")
        from fasa.modes import check_schedule_modes, parse_mode
        from fasa.policies.loading import resolve
        from fasa.schedule_file import read_schedule

        if self.schedule is not None:  # the tuned schedule's mode, sampler and K (checked below)
            read_schedule(self.schedule)
            object.__setattr__(self, "mode", f"schedule:{self.schedule}")
        named = parse_mode(self.mode).schedule  # --schedule, or a schedule:PATH mode named directly
        tuned = None if named is None else read_schedule(named)
        resolved = resolve(
            self.policy,
            self.policy_format,
            self.sampler,
            self.base_steps,
            tuned=None if tuned is None else (tuned.sampler, tuned.base_steps),
            command="fasa serve",
            allowed=("fasa", "python"),
        )
        object.__setattr__(self, "sampler", resolved.sampler)
        object.__setattr__(self, "base_steps", resolved.base_steps)
        if resolved.format == "python":
            self._check_runs_as_is()
        parse_mode(self.mode)
        check_schedule_modes([self.mode], self.sampler, self.base_steps, self.policy, self.force)
        if not 0 <= self.port <= 65535:
            raise UsageError(f"--port must be in [0, 65535], got {self.port}")
        if self.max_batch < 1 or self.max_message_bytes < 1:
            raise UsageError(
                f"--max-batch and --max-message-bytes must be >= 1, got {self.max_batch}, {self.max_message_bytes}"
            )
        if self.max_connections < 1 or self.max_buffered_bytes < 1:
            raise UsageError(
                f"--max-connections and --max-buffered-bytes must be >= 1, got {self.max_connections}, "
                f"{self.max_buffered_bytes}"
            )
        if self.max_buffered_bytes < 2 * self.max_message_bytes:
            # a robot's largest message, arriving, counts against the bound: below it that robot is always closed
            raise UsageError(
                f"--max-buffered-bytes {self.max_buffered_bytes} must be at least twice --max-message-bytes "
                f"{self.max_message_bytes}, else one robot's largest request alone fills it (closed with 1013)"
            )
        if not self.assembly_timeout > 0 or not self.grace >= 0:
            raise UsageError(
                f"--assembly-timeout must be > 0 and --grace >= 0, got {self.assembly_timeout}, {self.grace}"
            )
        if not self.idle_timeout > 0:
            raise UsageError(f"--idle-timeout must be > 0 seconds, got {self.idle_timeout}")
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"--threads must be >= 1, got {self.threads}")
        if self.api_key_file is not None:
            if self.api_key is not None:
                raise UsageError("give the API key once: --api-key or --api-key-file")
            object.__setattr__(self, "api_key", read_api_key(self.api_key_file))
        object.__setattr__(self, "api_key", api_key_or_env(self.api_key))
        if self.api_key is not None and (not self.api_key.strip() or self.api_key != self.api_key.strip()):
            # the server strips what a client sends: an empty key would admit `Api-Key` alone, a padded one nobody
            raise UsageError("--api-key (or $FASA_API_KEY) must be a non-empty key without surrounding whitespace")

    def _check_runs_as_is(self) -> None:
        """--policy-format python: an engine other than eager only through the policy's use_engine."""
        from fasa.policies.formats import runs_as_is

        if (self.engine not in (None, "eager", "traced") or self.device != "cpu") and runs_as_is(str(self.policy)):
            raise UsageError(f"--engine/--device: {self.policy} has no use_engine; it runs as it is")


def _warn_unconfirmed(mode: str) -> None:
    """One line on stderr where the schedule served was never confirmed on fresh seeds (it still serves)."""
    import sys

    from fasa.modes import parse_mode
    from fasa.schedule_file import read_schedule

    path = parse_mode(mode).schedule
    if path is not None and not read_schedule(path).confirmed:
        print(
            f"fasa serve: warning: {path} was not confirmed on fresh seeds; rerun its `fasa tune` command (it is in "
            "the file) to confirm it",
            file=sys.stderr,
            flush=True,
        )


def _batching_text(service, max_batch: int) -> str:
    if service.batch is None:
        return "one request at a time (the policy has no batching())"
    return f"batching up to {max_batch}" if max_batch > 1 else "no batching"


def file_handles_for(max_connections: int) -> str | None:
    """Raise this process's soft limit on open files to what ``max_connections`` connections and as many
    handshakes need (else a handshake flood meets the limit first, and asyncio logs an error per accept
    retry); the one-line warning when the hard limit is lower, else None."""
    import resource

    from fasa.serve.limits import HANDSHAKE_BURST

    # open connections, handshakes under way at their most, and the process's own files
    needed = (1 + HANDSHAKE_BURST) * max_connections + 64
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= needed:
        return None
    raised = needed if hard == resource.RLIM_INFINITY else min(needed, hard)
    resource.setrlimit(resource.RLIMIT_NOFILE, (raised, hard))
    if raised < needed:
        return (
            f"fasa serve: warning: the open-file limit is {raised} (hard), below the {needed} that --max-connections "
            f"{max_connections} needs under a handshake flood; lower --max-connections or raise `ulimit -n`"
        )
    return None


def read_api_key(path: Path) -> str:
    """The key in ``path``: its first line without surrounding whitespace; a UsageError names what is wrong."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # a byte order mark (Windows editors) is not the key
    except (OSError, UnicodeDecodeError) as error:
        raise UsageError(f"--api-key-file {path}: cannot read it ({type(error).__name__}: {error})") from None
    key = text.strip().split("\n")[0].strip() if text.strip() else ""
    if not key:
        raise UsageError(f"--api-key-file {path}: the file holds no key")
    return key


def exposure_warning(host: str, api_key: str | None) -> str | None:
    """The warning to print when ``host`` reaches beyond this machine and no API key is asked, else None."""
    import ipaddress
    import socket

    if api_key:
        return None
    if host in ("", "0.0.0.0", "::"):
        reach = "every interface"
    else:
        try:
            addresses = [ipaddress.ip_address(host.strip("[]").split("%")[0])]
        except ValueError:  # a host name: what it resolves to decides
            try:
                infos = socket.getaddrinfo(host, None)
                addresses = [ipaddress.ip_address(info[4][0].split("%")[0]) for info in infos]
            except (OSError, ValueError):
                addresses = []
        if addresses and all(address.is_loopback for address in addresses):
            return None
        reach = host
    return (
        f"fasa serve: warning: serving on {reach} without an API key: anyone who reaches the port can use the policy "
        "(set --api-key-file or $FASA_API_KEY)"
    )


class _Interrupted(BaseException):
    """SIGTERM or SIGINT while the server loads (before its event loop handles the signals itself)."""


def _interrupt(number: int, frame: object) -> None:
    import signal

    raise _Interrupted(signal.Signals(number).name)


def serve(args: ServeArgs) -> None:
    import asyncio
    import logging
    import signal
    import sys

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # one line per connection (opened, closed with its code) and per refused request
    logging.getLogger("fasa.serve").setLevel(logging.INFO)
    # loading and tracing take seconds: a signal then stops the process with one line, not a traceback
    previous = {number: signal.signal(number, _interrupt) for number in (signal.SIGTERM, signal.SIGINT)}
    service = None
    try:
        print(f"fasa serve: loading {args.policy} ({args.sampler} K={args.base_steps}, mode {args.mode})", flush=True)
        _warn_unconfirmed(args.mode)
        import torch

        from fasa.runtime import policy_option
        from fasa.serve.server import PolicyServer, load_service

        if args.threads is not None:
            torch.set_num_threads(args.threads)
        fastest = args.engine is None and args.trace and args.device == "cpu" and args.policy_format == "fasa"
        asked = "auto" if fastest else args.engine  # the fastest engine is the default
        service = load_service(
            str(args.policy),
            sampler=args.sampler,
            base_steps=args.base_steps,
            mode=args.mode,
            max_batch=args.max_batch,
            trace=args.trace and asked in (None, "traced") and args.device == "cpu",
            warm_up=asked in (None, "traced", "eager") and args.device == "cpu",
            policy_format=args.policy_format,
        )
        if asked not in (None, "traced", "eager") or args.device != "cpu":
            from fasa.serve.batching import use_engine

            engine = asked or ("traced" if args.trace else "eager")
            if service.batch is not None:
                use_engine(service.batch, service.policy, engine, args.device)
            else:  # the unbatched path samples through the policy's own generate
                service.policy.use_engine(engine, args.device)
            service.warm_up()  # also where auto measures its batch sizes
            print(f"fasa serve: denoiser engine {policy_option(service.policy, 'engine')}", flush=True)
        print(
            f"fasa serve: {service.name} on {args.sampler} K={args.base_steps}, mode {args.mode}, "
            f"{_batching_text(service, args.max_batch)}, "
            f"{'API key required' if args.api_key else 'no API key'}; at most {args.max_connections} connections, "
            f"{args.max_buffered_bytes} unread bytes in all, {args.assembly_timeout:g} s per message, "
            f"{args.idle_timeout:g} s idle",
            flush=True,
        )
        for warning in (exposure_warning(args.host, args.api_key), file_handles_for(args.max_connections)):
            if warning:
                print(warning, file=sys.stderr, flush=True)
        server = PolicyServer(
            service,
            api_key=args.api_key,
            max_message_bytes=args.max_message_bytes,
            max_connections=args.max_connections,
            assembly_timeout=args.assembly_timeout,
            max_buffered_bytes=args.max_buffered_bytes,
            idle_timeout=args.idle_timeout,
        )
        # from here the event loop handles both signals (serve_forever): stop accepting, drain, close with 1001
        stopped_by = asyncio.run(server.serve_forever(args.host, args.port, grace=args.grace))
        print(f"fasa serve: stopped by {stopped_by} after {server.requests} requests", flush=True)
    except _Interrupted as stop:
        what = "while loading the policy" if service is None else "while starting"
        print(f"fasa serve: stopped by {stop.args[0]} {what}; nothing was served", file=sys.stderr, flush=True)
        raise SystemExit(130 if stop.args[0] == "SIGINT" else 143) from None
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        if service is not None:
            service.close()


__all__ = ["ServeArgs", "exposure_warning", "file_handles_for", "read_api_key", "serve"]
