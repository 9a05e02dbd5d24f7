"""The engine a new run samples on when the command line names none: the fastest this machine has for the policy.

``auto`` (:class:`~fasa.sampling.engines.AutoEngine`) is the default of `fasa eval` and `fasa tune`: before the run
folder is written, the policy's denoiser is measured on every engine this machine has (traced torch, ONNX Runtime,
OpenVINO where installed) at the batch of one request, the fastest is kept in the cache beside the exported graph,
and run.json records that engine by name, so the workers, a resumed run and anyone reproducing it run the same one.
A run folder that exists keeps the engine it recorded; a policy format that brings its own modules (LeRobot's, a
Python policy) keeps its own default.
"""

from __future__ import annotations

from typing import Any

from fasa.results_io import RUN_FILE


def run_engine(args: Any) -> str | None:
    """What ``args`` (an EvalArgs) samples on, as run.json records it: the engine asked for, with ``auto`` resolved
    to the engine it measured fastest; for a new run of a fasa checkpoint without --engine/--trace, ``auto``'s
    answer too. None: the run folder exists (it keeps its engine) or the format chooses (open_run's default)."""
    choice = args.engine_choice
    if choice not in (None, "auto"):
        return choice
    if choice is None and ((args.out_dir / RUN_FILE).exists() or args.policy_format != "fasa"):
        return None
    if args.server is not None or args.policy_format != "fasa":
        return choice
    return measured_fastest(args.policy_dir, args.sampler, args.base_steps, args.device, args.threads)


def measured_fastest(policy_dir: Any, sampler: str, base_steps: int, device: str = "cpu", threads: int = 1) -> str:
    """The engine ``auto`` picks for one request of the checkpoint in ``policy_dir`` on this machine (measured on
    first use, then read from the cache; traced, with one line on stderr saying why, where nothing else can run)."""
    return _measured(policy_dir, sampler, base_steps, device, threads)[0]


def engine_ratio(policy_dir: Any, sampler: str, base_steps: int, device: str = "cpu", threads: int = 1) -> float:
    """How many times faster one denoiser call of batch 1 is on the engine ``auto`` picks than on traced torch, as
    ``auto`` measured them (interleaved rounds, medians, on this machine; read from the cache after the first)."""
    name, timings = _measured(policy_dir, sampler, base_steps, device, threads)
    return timings["traced"] / timings[name] if timings.get(name) and timings.get("traced") else 1.0


def _measured(policy_dir: Any, sampler: str, base_steps: int, device: str, threads: int) -> tuple[str, dict]:
    import torch

    from fasa.policies.formats import policy_format
    from fasa.sampling.engines.build import fastest_engine

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)  # what each worker runs with: the measurement must be of the same threads
    try:
        policy = policy_format("fasa").load(str(policy_dir), sampler, base_steps)
        policy.use_engine("auto", device, threads=threads)
        name = fastest_engine(policy._traced, policy.denoiser_signature, batch=1, device=device)
        return name, dict(getattr(policy._traced, "timings", {}).get(1, {}))
    finally:
        torch.set_num_threads(previous)


__all__ = ["engine_ratio", "measured_fastest", "run_engine"]
