"""`fasa timing`: the controller's decision time, the samplers' per-step overhead and every engine's denoiser
call, written as JSON (and with --readme, the README's speed section); heavy imports happen when it runs."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError


@dataclass(frozen=True)
class TimingArgs:
    """Measure the controller's decision time, the samplers' per-step overhead, and every engine's denoiser
    call (batch 1 and 8, 1 and 2 threads) and whole request (U-Net DDIM 16 and DPM-Solver++ 5, DiT DPM-Solver++ 5,
    flow Euler 10) on the shipped PickCube policies, in interleaved rounds, as ratios to the traced denoiser;
    write JSON (and with --readme, the README's speed section)."""

    out: Path = Path("results/timing.json")
    num_steps: int = 20
    """Denoising steps per timed sampler call."""
    repeats: int = 15
    threads: int | None = None
    """torch CPU threads of the controller and sampler figures (default: torch's choice)."""
    engines: tuple[str, ...] = ("eager", "traced", "onnxruntime", "openvino")
    """Engines to time (traced, the reference of the ratios, is always timed)."""
    engine_threads: tuple[int, ...] = (1, 2)
    """Thread counts of the per-call figures (the per-request ones use the first)."""
    batches: tuple[int, ...] = (1, 8)
    """Batch sizes of the per-call figures."""
    rounds: int = 15
    """Interleaved rounds per engine figure (each figure is the median over rounds)."""
    readme: Path | None = None
    """Rewrite the speed section between the engine-timing markers of this README from the result."""
    skip_engines: bool = False
    """Only the controller and sampler figures (the file's former content)."""
    device: str = "cpu"
    """Where the engine figures run: cpu, or cuda (torch on the GPU, and ONNX Runtime's CUDA provider where
    onnxruntime-gpu is installed; OpenVINO is left out there)."""

    def __post_init__(self) -> None:
        from fasa.sampling.options import check_options

        check_options(None, self.device)
        if self.num_steps < 1 or self.repeats < 1:
            raise UsageError(f"--num-steps and --repeats must be >= 1, got {self.num_steps}, {self.repeats}")
        if self.rounds < 1:
            raise UsageError(f"--rounds must be >= 1, got {self.rounds}")
        if self.threads is not None and self.threads < 1:
            raise UsageError(f"--threads must be >= 1, got {self.threads}")
        from fasa.sampling.options import ENGINES

        unknown = [e for e in self.engines if e not in ENGINES or e == "auto"]
        if unknown:
            raise UsageError(f"--engines takes {[e for e in ENGINES if e != 'auto']}, got {unknown}")
        if not self.engine_threads or not self.batches or min(self.engine_threads + self.batches) < 1:
            raise UsageError(f"--engine-threads and --batches must be >= 1, got {self.engine_threads}, {self.batches}")


def timing(args: TimingArgs) -> None:
    from fasa.bench.timing import controller_decision_us, sampler_overhead
    from fasa.io import write_json_atomic
    from fasa.provenance import cpu_model, machine

    result = {
        "machine": f"{machine()}, {cpu_model()}",
        "command": "fasa timing " + " ".join(sys.argv[2:]),
        "controller": controller_decision_us(),
        "sampler": sampler_overhead(args.num_steps, args.repeats, args.threads),
    }
    if not args.skip_engines:
        from fasa.bench.timing import engine_timing, format_engines, write_readme_block

        engines = tuple(e for e in args.engines if args.device == "cpu" or e != "openvino")
        result["engines"] = engine_timing(engines, args.engine_threads, args.batches, args.rounds, args.device)
        print(format_engines(result["engines"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, result)
    if args.readme is not None and "engines" in result:
        write_readme_block(args.readme, result, args.out)
    print(json.dumps({k: v for k, v in result.items() if k != "engines"}, indent=2))


__all__ = ["TimingArgs", "timing"]
