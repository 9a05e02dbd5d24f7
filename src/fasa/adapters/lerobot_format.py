"""``--policy-format lerobot``: LeRobot's saved DiffusionPolicy folder as a policy format of the harness.

Importing this module registers the format in the policy layer's registry
(:func:`fasa.policies.formats.register_format`); the commands that take it import this module, so the policy layer
never imports the integration above it. Light to import: LeRobot loads when a policy does
(:mod:`fasa.adapters.lerobot_eval`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fasa.adapters.lerobot_eval import SCHEDULERS, load_policy, own_sampling, read_config, read_stats, run_episode
from fasa.errors import UsageError
from fasa.policies.formats import PolicyFormat, register_format


def _load(source: str, sampler: str, base_steps: int) -> Any:
    return load_policy(Path(source), sampler, base_steps)


def _own(source: str) -> tuple[str, int] | None:
    return own_sampling(read_config(Path(source)))


def _check(source: str, sampler: str, base_steps: int, own: tuple[str, int] | None) -> None:
    if sampler not in SCHEDULERS:
        raise UsageError(f"--sampler {sampler}: a LeRobot DiffusionPolicy samples with {', '.join(SCHEDULERS)}")


def _describe(source: str) -> tuple[dict, int | None]:
    # LeRobot's config.json; FASA's statistics in fasa_stats.json beside it
    config = read_config(Path(source))
    return {"fasa_stats": read_stats(Path(source)), "lerobot_config": config}, config["num_train_timesteps"]


LEROBOT_FORMAT = register_format(
    PolicyFormat(
        "lerobot",
        "LeRobot's saved DiffusionPolicy folder (fasa eval, in LeRobot's venv)",
        _load,
        _own,
        _describe,
        _check,
        run_episode=run_episode,
    )
)
"""The format's entry, registered when this module is imported."""


__all__ = ["LEROBOT_FORMAT"]
