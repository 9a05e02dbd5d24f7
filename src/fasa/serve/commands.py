"""The `fasa serve` and `fasa loadtest` commands (their arguments; heavy imports happen when they run)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError

DEFAULT_RECORDING = "results/serve/episodes/PickCube-v1.npz"


def _default_recording() -> Path:
    from fasa.paths import checkout_root

    local = Path(DEFAULT_RECORDING)
    if local.is_file() or checkout_root() is None:
        return local
    return checkout_root() / DEFAULT_RECORDING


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
    """Checkpoint folder (model.safetensors + config.json), e.g. checkpoints/PickCube-v1."""
    sampler: str | None = None
    """ddim, ddpm, dpm (DPM-Solver++) or euler (a flow policy's); default ddim, or the policy's own where
    its objective has no ddim (a flow policy: euler)."""
    base_steps: int | None = None
    """K of the baseline; default the policy's own K with its own sampler, else 16 for ddim and dpm, 100 for
    ddpm (as `fasa eval`)."""
    mode: str = "fasa"
    """An evaluation mode, as `fasa eval --modes` names them: baseline, fasa, fasa-plus,
    fasa-force-free, range-only, step-only, static-N, or an adaptive one with options in brackets."""
    host: str = "127.0.0.1"
    """Interface to bind; loopback by default (0.0.0.0 serves every interface)."""
    port: int = 8000
    api_key: str | None = None
    """Refuse a connection without the header `Authorization: Api-Key KEY` (what openpi's client
    sends). Default: $FASA_API_KEY when set, else no key."""
    max_batch: int = 32
    """Most samples denoised in one batched call; 1 turns batching off (one request at a time)."""
    max_message_bytes: int = 1 << 20
    """Largest request read (1 MiB); a bigger one closes its connection with code 1009."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""
    trace: bool = True
    """Denoise through a traced, frozen U-Net (same actions, faster on a CPU)."""

    def __post_init__(self) -> None:
        from fasa.eval.evaluate import SAMPLERS, default_base_steps, policy_config
        from fasa.eval.modes import parse_mode
        from fasa.policies.diffusion_policy.configuration import OBJECTIVE_KINDS

        try:
            config = policy_config(self.policy)
        except Exception:
            config = None  # load_service names what is wrong with the folder
        if self.sampler is None:
            # the protocol's default is ddim; a policy whose objective has none (flow) samples with its own
            takes_ddim = config is None or "ddim" in OBJECTIVE_KINDS[config.objective].samplers
            object.__setattr__(self, "sampler", "ddim" if takes_ddim else config.sampler)
        if self.sampler not in SAMPLERS:
            raise UsageError(f"--sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.base_steps is None:
            own = None if config is None else (config.sampler, config.num_inference_steps)
            object.__setattr__(self, "base_steps", default_base_steps(self.sampler, own))
        if self.base_steps < 1:
            raise UsageError(f"--base-steps must be >= 1, got {self.base_steps}")
        parse_mode(self.mode)
        if not 0 <= self.port <= 65535:
            raise UsageError(f"--port must be in [0, 65535], got {self.port}")
        if self.max_batch < 1 or self.max_message_bytes < 1:
            raise UsageError(
                f"--max-batch and --max-message-bytes must be >= 1, got {self.max_batch}, {self.max_message_bytes}"
            )
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"--threads must be >= 1, got {self.threads}")
        if self.api_key is None and os.environ.get("FASA_API_KEY"):
            object.__setattr__(self, "api_key", os.environ["FASA_API_KEY"])


def serve(args: ServeArgs) -> None:
    import asyncio
    import logging

    import torch

    from fasa.serve.server import PolicyServer, load_service

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    service = load_service(
        str(args.policy),
        sampler=args.sampler,
        base_steps=args.base_steps,
        mode=args.mode,
        max_batch=args.max_batch,
        trace=args.trace,
    )
    print(
        f"fasa serve: {service.name} on {args.sampler} K={args.base_steps}, mode {args.mode}, "
        f"{'batching up to ' + str(args.max_batch) if args.max_batch > 1 else 'no batching'}, "
        f"{'API key required' if args.api_key else 'no API key'}",
        flush=True,
    )
    server = PolicyServer(service, api_key=args.api_key, max_message_bytes=args.max_message_bytes)
    try:
        asyncio.run(server.serve_forever(args.host, args.port))
    except KeyboardInterrupt:
        pass
    finally:
        service.close()


@dataclass(frozen=True)
class LoadtestArgs:
    """Drive N simulated robots against a running `fasa serve` and report requests per second,
    latency p50/p95/p99, errors and steps per request.

    Each robot is one connection replaying recorded demonstration episodes (observation windows and
    finger forces, `reset` at each episode's first request, `seed` as `fasa eval` seeds requests),
    episode after episode, until the duration is over.
    """

    url: str = "ws://127.0.0.1:8000"
    clients: int = 1
    """Simulated robots (one connection each)."""
    duration: float = 10.0
    """Seconds measured, after the warm-up."""
    warmup: float = 2.0
    """Seconds run first and not counted."""
    rate: float = 0.0
    """Requests per second per robot (a robot asks for a chunk every act_horizon control steps:
    20 Hz control / 8 = 2.5); 0 sends the next request as soon as the reply comes."""
    episodes: Path | None = None
    """A recording (scripts/record_serve_episodes.py); default results/serve/episodes/PickCube-v1.npz."""
    api_key: str | None = None
    """Sent as `Authorization: Api-Key KEY`; default $FASA_API_KEY when set."""
    out: Path | None = None
    """Write the report as JSON here (atomically)."""
    label: str | None = None
    """A name for this configuration, stored in the report."""
    seed: int = 0
    """Seeds the robots' start phases."""

    def __post_init__(self) -> None:
        if not self.url.startswith(("ws://", "wss://")):
            raise UsageError(f"--url must start with ws:// or wss://, got {self.url!r}")
        if self.clients < 1 or self.duration <= 0 or self.warmup < 0 or self.rate < 0:
            raise UsageError(
                f"need --clients >= 1, --duration > 0, --warmup >= 0 and --rate >= 0, got {self.clients}, "
                f"{self.duration}, {self.warmup}, {self.rate}"
            )
        if self.api_key is None and os.environ.get("FASA_API_KEY"):
            object.__setattr__(self, "api_key", os.environ["FASA_API_KEY"])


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


def loadtest(args: LoadtestArgs) -> dict:
    import asyncio
    import sys

    from fasa.io import write_json_atomic
    from fasa.provenance import cpu_model, machine
    from fasa.serve.loadtest import format_report, load_episodes, run_loadtest

    path = args.episodes or _default_recording()
    episodes, meta = load_episodes(path)
    report = asyncio.run(
        run_loadtest(
            args.url,
            episodes,
            args.clients,
            args.duration,
            rate=args.rate,
            warmup=args.warmup,
            api_key=args.api_key,
            seed=args.seed,
        )
    )
    report = {
        "label": args.label,
        "command": "fasa loadtest " + " ".join(_redacted(sys.argv[2:])),
        "machine": f"{machine()}, {cpu_model()}",
        "recording": {"path": str(path), **{k: meta.get(k) for k in ("task", "episodes", "requests")}},
        **report,
    }
    print(format_report(report))
    if args.out is not None:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(args.out), report)
    return report


__all__ = ["LoadtestArgs", "ServeArgs", "loadtest", "serve"]
