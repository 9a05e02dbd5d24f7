"""`fasa train`: train a Diffusion Policy on motion-planned demonstrations, on a CPU.

``--policy-class`` picks one of the family (:data:`POLICY_CLASSES`): ``unet``, the reference
Diffusion Policy; ``dit``, an RDT-style diffusion transformer; ``flow``, the same transformer
trained by flow matching. The three share everything else (windows, normalization, encoders,
checkpoint format, tracing, the FASA policy); the options after ``--policy-class`` override
its preset.

:func:`train` runs the steps of :mod:`fasa.policies.diffusion_policy.training` in order:
load the demonstrations, build the model variant the arguments ask for, optimize (with
checkpoint and resume) and export. This module imports no torch, so the command line can
read :class:`TrainArgs` without loading it.

Resumable: ``OUT/state.safetensors`` holds the model, its EMA, the optimizer moments,
torch's and numpy's RNG states and the step (in one file, replaced atomically every
``checkpoint_every`` iterations), so a killed run started again with the same command
continues where it stopped, with the weights an uninterrupted run would have. The EMA
weights are exported to ``OUT/policy`` at the end.
"""

from __future__ import annotations

import json
from pathlib import Path

from fasa.errors import UsageError
from fasa.policies.diffusion_policy.training_args import (
    LEGACY_RECIPE,
    POLICY_CLASSES,
    RESUME_MAY_CHANGE,
    STATE_FILE,
    TrainArgs,
)


# -- the whole run ----------------------------------------------------------------------------
def train(args: TrainArgs, stop_after: int | None = None) -> Path | None:
    """Train (or resume) and export the EMA policy; returns the exported policy folder, or None
    where ``stop_after`` (a step count) ended the run early, its state saved for a later call to resume."""
    import torch

    from fasa.policies.diffusion_policy import training

    if args.threads:
        torch.set_num_threads(args.threads)
    run = args.run_dir
    if (run / STATE_FILE).exists():
        _check_resumable(run, args)
    demos = training.load_demonstrations(args)  # missing demonstrations fail before a run folder exists
    run.mkdir(parents=True, exist_ok=True)
    state = run / STATE_FILE
    torch.manual_seed(args.seed)  # the weights' initialization, then the batches and the noise
    model, targets = training.build_model(args, demos)
    batches = training.make_batches(model, demos, targets)
    ema, seconds = training.optimize(model, batches, args, state, stop_after)
    if stop_after is not None and stop_after < args.iterations:
        return None
    export = training.export_policy(model.config, ema, demos, args, len(batches), seconds)
    print(f"exported EMA policy to {export} ({seconds / 60:.1f} min of training)")
    return export


def _check_resumable(run: Path, args: TrainArgs) -> None:
    """Refuse to resume a run folder that was started with other settings (the weights would not fit)."""
    stored_path = run / "args.json"
    if not stored_path.exists():
        return
    stored = json.loads(stored_path.read_text())
    # a key the folder's args.json lacks predates it: read it as that run had it, the first recipe's
    current, defaults = args.to_json(), TrainArgs(recipe=stored.get("recipe", LEGACY_RECIPE)).to_json()
    changed = [
        f"{key} {stored.get(key, defaults[key])!r} -> {value!r}"
        for key, value in current.items()
        if key not in RESUME_MAY_CHANGE and stored.get(key, defaults[key]) != value
    ]
    if changed:
        own = stored.get("recipe", LEGACY_RECIPE)
        hint = f"resume it with --recipe {own}" if own != args.recipe else "resume it with its own settings"
        raise UsageError(
            f"{run} holds a run started with other settings ({'; '.join(changed)}); {hint} or train into a new --out"
        )


def main(args: TrainArgs) -> None:
    train(args)


__all__ = ["POLICY_CLASSES", "RESUME_MAY_CHANGE", "STATE_FILE", "TrainArgs", "main", "train"]
