"""Which policy `fasa serve` runs, under which mode: :func:`load_service` resolves a policy folder (or a user's
factory) and a mode name into a ready :class:`~fasa.serve.service.PolicyService`; user mistakes are one-line
UsageErrors."""

from __future__ import annotations

from typing import Any

from fasa.probe import check_probe_host
from fasa.serve.service import PolicyService


def load_service(
    policy_dir: str,
    *,
    sampler: str = "ddim",
    base_steps: int = 16,
    mode: str = "fasa",
    max_batch: int | None = 32,
    trace: bool = True,
    warm_up: bool = True,
    policy_format: str = "fasa",
) -> PolicyService:
    """A service for a policy under an evaluation mode (``fasa eval``'s names; not static-match).

    ``policy_format`` (:mod:`fasa.policies.formats`): ``fasa``, a checkpoint folder, loaded through the project's
    safetensors + JSON loader only; ``python``, ``MODULE:FACTORY`` or ``path/to/file.py:FACTORY`` returning a
    FASAPolicy. User mistakes are UsageErrors.
    """
    from fasa.errors import UsageError
    from fasa.modes import parse_mode

    entry = _serve_format(policy_format)
    if parse_mode(mode).kind == "static-match":
        raise UsageError(f"{mode} needs a measured run; serve a fixed schedule with static-N instead")
    if entry.name == "fasa":
        policy, config, name, weights = _load_checkpoint(policy_dir, sampler, base_steps, mode, trace)
    else:
        policy, config, name, weights = _load_python(policy_dir, sampler, base_steps, mode, trace)
    service = PolicyService(
        policy,
        config,
        name=name,
        mode=mode,
        sampler=sampler,
        max_batch=max_batch,
        use_force=config.w_force > 0,
    )
    service.weights = weights
    if warm_up:
        service.warm_up()
    return service


def _serve_format(name: str) -> Any:
    from fasa.policies.formats import policy_format

    return policy_format(name, "fasa serve", ("fasa", "python"))


def _load_checkpoint(policy_dir: str, sampler: str, base_steps: int, mode: str, trace: bool) -> tuple:
    """The project's checkpoint folder: (policy, config, name, weights)."""
    from pathlib import Path

    from fasa.io import read_json_object, weights_digest
    from fasa.modes import runnable_configs
    from fasa.paths import require_policy
    from fasa.policies.formats import check_sampler, policy_config

    folder = require_policy(Path(policy_dir))
    meta = read_json_object(folder / "config.json")
    trained = policy_config(folder)
    check_sampler(folder, trained, sampler)
    config = runnable_configs([mode], base_steps, meta.get("fasa_stats"), trained.max_steps)[mode]
    check_probe_host(config, mode, "fasa serve")
    policy = _serve_format("fasa").load(str(folder), sampler, base_steps)
    if trace:
        policy.trace_for_inference()
    return policy, config, folder.name, weights_digest(folder)


def _load_python(spec: str, sampler: str, base_steps: int, mode: str, trace: bool) -> tuple:
    """A user's FASAPolicy from its factory: (policy, config, name, weights). ``trace`` asks for its use_engine's
    traced engine where it has one (a policy without runs as it is)."""
    from fasa.modes import runnable_configs
    from fasa.runtime import policy_option

    policy = _serve_format("python").load(spec, sampler, base_steps)
    config = runnable_configs([mode], base_steps, policy_option(policy, "fasa_stats"), None)[mode]
    check_probe_host(config, mode, "fasa serve")
    if trace and callable(getattr(policy, "use_engine", None)):
        policy.use_engine("traced", "cpu")
    return policy, config, spec, None


__all__ = ["load_service"]
