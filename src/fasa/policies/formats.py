"""Policy formats: how `fasa eval`, `fasa serve` and `fasa calibrate` turn ``--policy-format F --policy P`` into a
policy, one registry for every command.

- ``fasa``: a checkpoint folder of this project (config.json + model.safetensors), loaded through the project's
  safetensors + JSON loader.
- ``lerobot``: LeRobot's saved DiffusionPolicy folder, run with LeRobot's own processors in its own episode loop
  (``fasa eval`` only; needs LeRobot's venv). The LeRobot integration registers it
  (:mod:`fasa.adapters.lerobot_format`, with :func:`register_format`): the policy layer does not import it.
- ``python``: ``MODULE:FACTORY`` (a dotted module path) or ``path/to/file.py:FACTORY``; the factory is called with
  no arguments and must return a :class:`fasa.policy_protocol.FASAPolicy` (base_steps, encode, generate; the optional
  members of :data:`fasa.policy_protocol.POLICY_DEFAULTS` where it has them). The code is imported and run, nothing is
  unpickled: a factory is code you trust, as any import is.

The sampler and K a command runs a policy at follow one rule, :func:`fasa.policies.loading.resolve`: each format
here says what the policy's own are (``own_sampling``) and which others it can take (``check_sampling``).
Nothing here imports torch or the simulator until a format loads a policy.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fasa.errors import UsageError


@dataclass(frozen=True)
class PolicyFormat:
    """One way to name a policy on the command line."""

    name: str
    summary: str
    load: Callable[[str, str, int], Any]
    """(source, sampler, base_steps) -> the policy sampling with that sampler at that K (for a format with its own
    episode loop, what ``run_episode`` takes)."""
    own_sampling: Callable[[str], tuple[str, int] | None]
    """The sampler and K the policy at ``source`` names as its own (None: unknown until it loads)."""
    describe: Callable[[str], tuple[dict, int | None]]
    """What a run records of the policy at ``source`` (``fasa_stats``; ``config.image_size`` of a camera policy;
    ``training.task`` where known) and the most steps its sampler may take (None: any)."""
    check_sampling: Callable[[str, str, int, tuple[str, int] | None], None]
    """(source, sampler, K, own) -> None, or a one-line UsageError where the policy at ``source`` cannot sample
    that way (``own``: what ``own_sampling`` gave); :func:`fasa.policies.loading.resolve` calls it."""
    run_episode: Callable[..., Any] | None = None
    """A format whose policy is no FASAPolicy runs episodes in its own loop:
    ``run_episode(loaded, config, env, seed, use_force=...)`` -> an EpisodeRecord. None: FASARuntime's rollout."""
    fixed_sampling: bool = False
    """The policy samples with its own sampler (a label, not one of fasa's names) unless it has ``use_sampler``."""


# -- fasa ----------------------------------------------------------------------------------


def policy_config(folder: Path) -> Any:
    """The DiffusionPolicyConfig of the checkpoint in ``folder`` (read without torch), or a UsageError naming the
    folder."""
    from fasa.io import read_json_object
    from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig

    meta = read_json_object(Path(folder) / "config.json")
    if "policy" not in meta or "config" not in meta:
        raise UsageError(f"{folder}: not a fasa policy checkpoint (its config.json names no policy and config)")
    try:
        return DiffusionPolicyConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as error:
        raise UsageError(f"{folder}/config.json: invalid policy config ({error})") from None


def own_sampling(folder: Path) -> tuple[str, int] | None:
    """The sampler and K a checkpoint names as its own baseline, or None where its config cannot be read
    (the command then reports the folder when it loads it)."""
    try:
        config = policy_config(folder)
    except Exception:
        return None
    return config.sampler, config.num_inference_steps


def check_sampler(folder: Path, config: Any, sampler: str) -> None:
    """Refuse a sampler the policy's objective does not take (a diffusers scheduler for a flow
    policy, euler for a diffusion one) in one line, before anything runs."""
    from fasa.policies.diffusion_policy.configuration import OBJECTIVE_KINDS

    kind = OBJECTIVE_KINDS.get(config.objective)
    if kind is not None and sampler not in kind.samplers:
        raise UsageError(
            f"--sampler {sampler}: {folder} is a {config.objective} policy, which samples with "
            f"{', '.join(kind.samplers)}"
        )


def _fasa_check(source: str, sampler: str, base_steps: int, own: tuple[str, int] | None) -> None:
    # a folder whose config cannot be read is named by the command when it loads it, not here
    from fasa.policies.diffusion_policy.configuration import SAMPLERS

    if sampler not in SAMPLERS:
        raise UsageError(f"--sampler must be one of {SAMPLERS}, got {sampler!r}")
    if own is not None:
        check_sampler(Path(source), policy_config(Path(source)), sampler)


def _fasa_load(source: str, sampler: str, base_steps: int) -> Any:
    from fasa.policies.diffusion_policy import DiffusionPolicy

    policy = DiffusionPolicy.load(source)
    policy.use_sampler(sampler, base_steps)
    return policy


def _fasa_own(source: str) -> tuple[str, int] | None:
    return own_sampling(Path(source))


def _fasa_describe(source: str) -> tuple[dict, int | None]:
    from fasa.io import read_json_object

    config = policy_config(Path(source))
    return read_json_object(Path(source) / "config.json"), config.max_steps


# -- python --------------------------------------------------------------------------------

_LOADED: dict[str, Any] = {}
"""Factories already called in this process, by their --policy text: a command that reads the policy's K before
its worker runs calls the factory once."""


def _import(module_name: str, spec: str) -> Any:
    path = Path(module_name)
    if module_name.endswith(".py") or "/" in module_name or "\\" in module_name:
        if not path.is_file():
            raise UsageError(f"--policy {spec}: no Python file {path}")
        name = f"fasa_user_policy_{abs(hash(str(path.resolve())))}"
        if name in sys.modules:
            return sys.modules[name]
        loader_spec = importlib.util.spec_from_file_location(name, path)
        if loader_spec is None or loader_spec.loader is None:
            raise UsageError(f"--policy {spec}: {path} cannot be imported as a Python module")
        module = importlib.util.module_from_spec(loader_spec)
        sys.modules[name] = module  # dataclasses and pickling by reference look the module up by its name
        try:
            loader_spec.loader.exec_module(module)
        except Exception as error:
            del sys.modules[name]
            raise UsageError(f"--policy {spec}: importing {path} raised {_one_line(error)}") from None
        return module
    import os

    if os.getcwd() not in sys.path and "" not in sys.path:
        # as `python -m` and uvicorn's MODULE:APP do: a module beside where the command runs imports
        sys.path.insert(0, os.getcwd())
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name is not None and (module_name == error.name or module_name.startswith(error.name + ".")):
            raise UsageError(
                f"--policy {spec}: no module named {error.name!r} (is it installed, or on PYTHONPATH?)"
            ) from None
        raise UsageError(f"--policy {spec}: importing {module_name} raised {_one_line(error)}") from None
    except Exception as error:
        raise UsageError(f"--policy {spec}: importing {module_name} raised {_one_line(error)}") from None


def _one_line(error: BaseException) -> str:
    return " ".join(f"{type(error).__name__}: {error}".split())


def load_python_policy(spec: str) -> Any:
    """The policy ``FACTORY()`` returns for ``spec`` = ``MODULE:FACTORY`` or ``path/to/file.py:FACTORY``, checked
    to be a FASAPolicy; every mistake (no module, no attribute, not a policy) is a one-line UsageError."""
    from fasa.policy_protocol import missing_members

    spec = str(spec)
    if spec in _LOADED:
        return _LOADED[spec]
    module_name, colon, attribute = spec.rpartition(":")
    if not colon or not module_name or not attribute:
        raise UsageError(f"--policy {spec}: --policy-format python takes MODULE:FACTORY or path/to/file.py:FACTORY")
    module = _import(module_name, spec)
    factory = getattr(module, attribute, None)
    if factory is None:
        raise UsageError(f"--policy {spec}: {module_name} has no attribute {attribute!r}")
    if not callable(factory):
        raise UsageError(f"--policy {spec}: {module_name}.{attribute} is a {type(factory).__name__}, not a factory")
    try:
        policy = factory()
    except Exception as error:
        raise UsageError(f"--policy {spec}: {attribute}() raised {_one_line(error)}") from None
    missing = missing_members(policy)
    if missing:
        raise UsageError(
            f"--policy {spec}: {attribute}() returned a {type(policy).__name__}, which is no FASAPolicy: "
            f"it lacks {', '.join(missing)}"
        )
    _LOADED[spec] = policy
    return policy


def _python_check(source: str, sampler: str, base_steps: int, own: tuple[str, int] | None) -> None:
    """Another sampler or K than its own only through its ``use_sampler``."""
    if (sampler, base_steps) != own and not callable(getattr(load_python_policy(source), "use_sampler", None)):
        raise UsageError(
            f"--sampler {sampler} --base-steps {base_steps}: {source} samples with {own[0]} K={own[1]} and has no "
            "use_sampler to change that"
        )


def runs_as_is(spec: str) -> bool:
    """--policy-format python: the policy has no ``use_engine`` (it runs eagerly, as it is)."""
    return not callable(getattr(load_python_policy(spec), "use_engine", None))


def _python_load(source: str, sampler: str, base_steps: int) -> Any:
    from fasa.policy_protocol import policy_option

    policy = load_python_policy(source)
    if (policy_option(policy, "sampler_name"), policy.base_steps) != (sampler, base_steps):
        switch = getattr(policy, "use_sampler", None)
        if not callable(switch):
            raise UsageError(
                f"--sampler {sampler} --base-steps {base_steps}: {source} samples with "
                f"{policy_option(policy, 'sampler_name')} K={policy.base_steps} and has no use_sampler"
            )
        switch(sampler, base_steps)
    return policy


def _python_own(source: str) -> tuple[str, int]:
    from fasa.policy_protocol import policy_option

    policy = load_python_policy(source)
    return policy_option(policy, "sampler_name"), policy.base_steps


def _python_describe(source: str) -> tuple[dict, int | None]:
    # the policy's own members (fasa.policy_protocol.POLICY_DEFAULTS); its K is unbounded as far as fasa knows
    from fasa.policy_protocol import policy_option

    policy = load_python_policy(source)
    image_size = policy_option(policy, "image_size") if policy_option(policy, "uses_images") else None
    return {"fasa_stats": policy_option(policy, "fasa_stats"), "config": {"image_size": image_size}}, None


FORMATS: dict[str, PolicyFormat] = {
    entry.name: entry
    for entry in (
        PolicyFormat("fasa", "a checkpoint folder of this project", _fasa_load, _fasa_own, _fasa_describe, _fasa_check),
        PolicyFormat(
            "python",
            "MODULE:FACTORY or path/to/file.py:FACTORY returning a FASAPolicy",
            _python_load,
            _python_own,
            _python_describe,
            _python_check,
            fixed_sampling=True,
        ),
    )
}
"""Every policy format, by the name --policy-format takes: this layer's own two, and those the integrations above
it add with :func:`register_format` (``lerobot``: :mod:`fasa.adapters.lerobot_format`)."""


def register_format(entry: PolicyFormat) -> PolicyFormat:
    """Add ``entry`` to :data:`FORMATS` under its name, so every command that looks formats up finds it.

    For a format whose code lives above the policy layer: its module registers it when imported, and the commands
    that take it import that module (the policy layer never imports it). Registering the same entry again is a
    no-op; another entry under a taken name is a ValueError."""
    known = FORMATS.get(entry.name)
    if known is not None and known != entry:
        raise ValueError(f"a policy format named {entry.name!r} is already registered")
    FORMATS[entry.name] = entry
    for name in sorted(FORMATS):  # listed by name, whichever module registered first
        FORMATS[name] = FORMATS.pop(name)
    return entry


def policy_format(name: str, command: str = "this command", allowed: tuple[str, ...] | None = None) -> PolicyFormat:
    """The format called ``name``; a UsageError lists the names (``allowed``: the ones ``command`` takes)."""
    names = tuple(FORMATS) if allowed is None else allowed
    if name not in names:
        raise UsageError(f"--policy-format must be one of {names} for {command}, got {name!r}")
    if name not in FORMATS:
        raise UsageError(f"--policy-format {name}: not registered in this process (its integration registers it)")
    return FORMATS[name]


def prepare_engine(policy: Any, engine: str | None, device: str = "cpu", source: str = "the policy") -> str:
    """Point ``policy`` at ``engine`` on ``device`` through its ``use_engine`` where it has one; a policy without
    takes only eager on the CPU (it runs as it is). Returns the engine that samples."""
    from fasa.policy_protocol import policy_option

    use = getattr(policy, "use_engine", None)
    if callable(use):
        use(engine, device)
    elif engine not in (None, "eager") or device != "cpu":
        raise UsageError(f"--engine {engine} --device {device}: {source} has no use_engine; it runs as it is (eager)")
    return policy_option(policy, "engine")


__all__ = [
    "FORMATS",
    "PolicyFormat",
    "check_sampler",
    "load_python_policy",
    "own_sampling",
    "policy_config",
    "policy_format",
    "prepare_engine",
    "register_format",
    "runs_as_is",
]
