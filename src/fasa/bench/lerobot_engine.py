"""What a LeRobot user gains per action chunk: LeRobot's DiffusionPolicy as LeRobot runs it (its eager U-Net)
against the same policy in :class:`~fasa.adapters.lerobot.FASALeRobotPolicy` at the same fixed K, its U-Net's
calls computed by fasa's engines. Interleaved rounds in one process, the same weights and noise; the chunks'
largest difference from LeRobot's is recorded beside the times.

Runs in LeRobot's venv (`make lerobot-sim`); nothing is downloaded: the policy is LeRobot's DiffusionPolicy built
from a config.json (default: the one `lerobot-train` wrote for PickCube, results/lerobot/train/policy_files), with
random weights, which cost the same time as trained ones.

    .venv-lerobot/bin/python -m fasa.bench.lerobot_engine --out results/engines/lerobot.json
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from fasa.io import write_json_atomic
from fasa.provenance import cpu_model

DEFAULT_CONFIG = Path("results/lerobot/train/policy_files")


@dataclass(frozen=True)
class LeRobotEngineArgs:
    """Per-chunk time of LeRobot's DiffusionPolicy, eager (LeRobot's own) against fasa's engines."""

    config: Path = DEFAULT_CONFIG
    """A LeRobot DiffusionPolicy folder holding config.json (only the config is read)."""
    engines: tuple[str, ...] = ("onnxruntime", "openvino")
    """fasa engines to time beside LeRobot's eager U-Net."""
    schedules: tuple[str, ...] = ("DDPM:100", "DDIM:16")
    """SCHEDULER:K pairs: the policy's own DDPM K=100, and DDIM at 16 steps."""
    rounds: int = 15
    """Interleaved rounds: each times one chunk of every variant, in turn."""
    threads: int = 1
    """torch intra-op threads, and the engines'."""
    out: Path | None = None
    """Where the JSON goes (written atomically); default: printed only."""

    def __post_init__(self) -> None:
        if not (self.config / "config.json").is_file():
            raise SystemExit(f"--config: {self.config} has no config.json")
        if self.rounds < 3 or self.threads < 1:
            raise SystemExit(f"--rounds must be >= 3 and --threads >= 1, got {self.rounds=}, {self.threads=}")
        for item in self.schedules:
            name, _, steps = item.partition(":")
            if name not in ("DDPM", "DDIM") or not steps.isdigit():
                raise SystemExit(f"--schedules: each is DDPM:K or DDIM:K, got {item!r}")


def _policy(args: LeRobotEngineArgs, scheduler: str, steps: int):
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    config = PreTrainedConfig.from_pretrained(str(args.config))
    config = dataclasses.replace(config, noise_scheduler_type=scheduler, num_inference_steps=steps, device="cpu")
    torch.manual_seed(0)
    return DiffusionPolicy(config).eval()


def _batch(policy) -> dict:
    import torch

    generator = torch.Generator().manual_seed(1)
    batch = {}
    for key, feature in policy.config.input_features.items():
        batch[key] = torch.rand(1, *feature.shape, generator=generator) * 2 - 1  # normalized units
    return batch


def measure(args: LeRobotEngineArgs) -> dict:
    """Medians per chunk of every variant, their ratios to LeRobot's, and the chunks' largest difference."""
    import torch

    from fasa.adapters.lerobot import FASALeRobotPolicy
    from fasa.config import FASAConfig

    torch.set_num_threads(args.threads)
    results = []
    for item in args.schedules:
        scheduler, steps = item.split(":")[0], int(item.split(":")[1])
        policy = _policy(args, scheduler, steps)
        fixed = FASAConfig(base_steps=steps, mode="baseline", min_steps=1, max_steps=steps)
        variants = {"lerobot": policy, "fasa-eager": FASALeRobotPolicy(policy, fixed)}
        for engine in args.engines:
            variants[f"fasa-{engine}"] = FASALeRobotPolicy(policy, fixed, engine=engine, threads=args.threads)
        batch = _batch(policy)

        def chunk(variant, batch=batch):
            variant.reset()  # an empty action queue: this call generates a chunk
            torch.manual_seed(2)
            with torch.inference_mode():
                return variant.select_action(dict(batch))

        reference = chunk(policy)
        difference = {name: float((chunk(v) - reference).abs().max()) for name, v in variants.items()}  # warm-up too
        times: dict[str, list[float]] = {name: [] for name in variants}
        for _ in range(args.rounds):
            for name, variant in variants.items():
                start = time.perf_counter()
                chunk(variant)
                times[name].append((time.perf_counter() - start) * 1e3)
        medians = {name: statistics.median(values) for name, values in times.items()}
        engines = {name: getattr(v, "engine", "eager") for name, v in variants.items()}
        results.append(
            {
                "scheduler": scheduler,
                "steps": steps,
                "median_ms": medians,
                "ratio_to_lerobot": {name: medians[name] / medians["lerobot"] for name in variants},
                "speedup_over_lerobot": {name: medians["lerobot"] / medians[name] for name in variants},
                "max_abs_difference": difference,
                "engine_running": engines,
                "all_ms": times,
            }
        )
        row = ", ".join(f"{name} {ms:.1f} ms ({medians['lerobot'] / ms:.2f}x)" for name, ms in medians.items())
        print(f"{scheduler}-{steps}: {row}", flush=True)
    import lerobot

    return {
        "what": "ms per action chunk (select_action on an empty queue), medians of interleaved rounds",
        "command": "python -m fasa.bench.lerobot_engine" + (f" --out {args.out}" if args.out else ""),
        "config": str(args.config),
        "rounds": args.rounds,
        "threads": args.threads,
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version()},
        "versions": {"torch": torch.__version__, "lerobot": lerobot.__version__, **_versions(args.engines)},
        "results": results,
    }


def _versions(engines: tuple[str, ...]) -> dict[str, str]:
    versions = {}
    for name in engines:
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = "missing"
    return versions


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(LeRobotEngineArgs, args=argv)
    report = measure(args)
    if args.out is not None:
        write_json_atomic(args.out, report)
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
