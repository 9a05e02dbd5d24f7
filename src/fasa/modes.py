"""The one registry of evaluation modes: a mode's name, what it means and how its config is built.

`fasa eval --modes`, `fasa serve --mode`, `fasa bench`, `fasa report` and `--help` all read this
table, so it lives below all of them rather than in the evaluation harness; a new mode is one new entry.
Three kinds of names:

- a fixed name (``baseline``, ``fasa``, ...): a controller configuration built from the
  policy's K and, for some, the MotionIndex statistics of its demonstrations;
- ``static-N``: every request at N steps (a fixed schedule below or above K);
- ``static-match`` / ``static-match:MODE``: a fixed schedule at MODE's measured mean step
  count (default MODE: fasa), run once MODE's episodes are done;
- ``schedule:PATH``: the configuration a `fasa tune` run chose, read from its schedule.json
  (``fasa eval --schedule PATH`` and ``fasa serve --schedule PATH`` name it so).

An adaptive name may carry options in brackets, so that one family traces a curve rather
than a point: ``fasa-plus[min=3,s0=4]``. The options (``OPTIONS``) set fields of the
family's ``FASAConfig``; the full name, options included, is the mode's name everywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fasa.config import FASAConfig
from fasa.errors import UsageError


@dataclass(frozen=True)
class Mode:
    """One entry of the registry."""

    name: str
    description: str
    build: Callable[[dict | None], dict]
    """The policy's fasa_stats (or None) -> the FASAConfig fields this mode sets besides K."""
    adaptive: bool = True
    """Whether the step count follows feedback (a static-match target must be adaptive, and only
    adaptive names take options)."""


def _needs_stats(name: str, stats: dict | None) -> dict:
    if not stats:
        raise UsageError(f"{name} needs the policy's fasa_stats (MotionIndex median/std of its demonstrations)")
    return stats


def _fasa_plus(stats: dict | None) -> dict:
    stats = _needs_stats("fasa-plus", stats)
    return {
        "contact_threshold": 0.5,
        "motion_center": stats["motion_median"],
        "motion_scale": max(stats["motion_std"], 1e-3),
    }


OPTIONS: dict[str, tuple[str, type, str]] = {
    "min": ("min_steps", int, "the step floor (default ceil(0.1 K))"),
    "max": ("max_steps", int, "the step ceiling (default K)"),
    "s0": ("s_min0", float, "the initial lower bound of the range (default K/2)"),
    "s1": ("s_max0", float, "the initial upper bound (default 2 s0)"),
    "beta": ("beta", float, "the offset of the range scale alpha (default 1.5)"),
    "tau": ("probe_tau", float, "the probe's cosine bin width (probe modes; smaller: more steps)"),
}
"""Options an adaptive name takes in brackets: option -> (FASAConfig field, type, meaning)."""


PROBE_TAU = 0.005
"""The probe modes' default tau (set with tau=): the shipped DDIM policies' probe cosines on their
calibration demonstrations (not evaluation episodes) put it near their knee."""


def static_config(k: int, steps: int) -> FASAConfig:
    """Every request at ``steps``: the baseline controller with its ceiling moved to N."""
    return FASAConfig(base_steps=k, mode="baseline", min_steps=1, max_steps=steps)


REGISTRY: dict[str, Mode] = {
    mode.name: mode
    for mode in (
        Mode("baseline", "the policy's fixed K steps on every request", lambda s: {"mode": "baseline"}, adaptive=False),
        Mode("fasa", "the paper's formulas, literally (both adaptors)", lambda s: {}),
        Mode(
            "fasa-plus",
            "fasa with a contact-aware force cosine (0.5 N) and the MotionIndex centred and scaled "
            "by the demonstrations' median and spread",
            _fasa_plus,
        ),
        Mode(
            "fasa-force-free",
            "fasa without the force signal (w_force = 0, the paper's LIBERO setting)",
            lambda s: {"w_force": 0.0},
        ),
        Mode(
            "range-only",
            "the range adaptor alone; samples at s_max (the paper's ablation)",
            lambda s: {"mode": "range_only"},
        ),
        Mode(
            "step-only",
            "the step adaptor alone; the bounds stay at their initial values",
            lambda s: {"mode": "step_only"},
        ),
        Mode(
            "probe",
            "the denoiser-consistency probe alone (ProbeFlow's rule, not the paper): two denoiser calls "
            f"measure how much the prediction moves and pick steps in [min, max] (default min 2, tau {PROBE_TAU}; "
            "a 2-step DDIM run evaluates at t = 0, so give DDIM min=3 or more)",
            lambda s: {"mode": "baseline", "min_steps": 2, "probe_tau": PROBE_TAU},
        ),
        Mode(
            "fasa-plus-probe",
            "fasa-plus sets each request's range, the probe picks the step count inside it",
            lambda s: {**_fasa_plus(s), "probe_tau": PROBE_TAU},
        ),
    )
}
STATIC = "static-N: every request at N steps"
STATIC_MATCH = "static-match[:MODE]: a fixed schedule at MODE's measured mean steps (MODE default fasa), run after it"
SCHEDULE = "schedule:PATH: the schedule a `fasa tune` run chose (its schedule.json; --schedule PATH adds it)"
SCHEDULE_PREFIX = "schedule:"


@dataclass(frozen=True)
class ModeName:
    """A parsed mode name."""

    name: str
    kind: str
    """``fixed`` (a registry entry, maybe with options), ``static``, ``static-match`` or ``schedule``."""
    steps: int | None = None
    """N of static-N."""
    target: str | None = None
    """MODE of static-match:MODE (its full name, options included)."""
    family: str | None = None
    """The registry entry of a fixed name."""
    options: tuple[tuple[str, float | int], ...] = ()
    """(FASAConfig field, value) pairs from the name's brackets."""
    schedule: str | None = None
    """PATH of schedule:PATH."""


def _parse_options(name: str, family: str, text: str) -> tuple[tuple[str, float | int], ...]:
    options = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or key not in OPTIONS:
            raise UsageError(f"bad option {item!r} in {name!r}; options are {', '.join(f'{k}=' for k in OPTIONS)}")
        field, kind, _ = OPTIONS[key]
        if field in options:
            raise UsageError(f"{name!r} sets {key} twice")
        try:
            options[field] = kind(value)
        except ValueError:
            raise UsageError(
                f"{name!r}: {key} needs {'an integer' if kind is int else 'a number'}, got {value!r}"
            ) from None
    return tuple(options.items())


def parse_mode(name: str) -> ModeName:
    """Validate a mode name (the only place mode names are parsed); a bad one is a UsageError."""
    if name in REGISTRY:
        return ModeName(name, "fixed", family=name)
    if name.startswith(SCHEDULE_PREFIX):
        path = name.removeprefix(SCHEDULE_PREFIX)
        if not path:
            raise UsageError(f"bad mode {name!r}: write schedule:PATH with PATH a schedule.json of `fasa tune`")
        return ModeName(name, "schedule", schedule=path)
    if name == "static-match" or name.startswith("static-match:"):
        target = name.split(":", 1)[1] if ":" in name else "fasa"
        if not is_adaptive(target):
            adaptive = [m for m, e in REGISTRY.items() if e.adaptive]
            raise UsageError(f"{name}: MODE must be one of {adaptive} (options allowed), got {target!r}")
        return ModeName(name, "static-match", target=target)
    if "[" in name:
        family, _, rest = name.partition("[")
        if not rest.endswith("]") or family not in REGISTRY:
            raise UsageError(
                f"bad mode {name!r}: write FAMILY[option=value,...] with FAMILY one of {', '.join(REGISTRY)}"
            )
        if not REGISTRY[family].adaptive:
            raise UsageError(f"{name!r}: only adaptive modes take options, not {family}")
        return ModeName(name, "fixed", family=family, options=_parse_options(name, family, rest[:-1]))
    if name.startswith("static-"):
        steps = name.removeprefix("static-")
        if not steps.isdigit() or int(steps) < 1:
            raise UsageError(f"bad mode {name!r}: static-N needs an integer N >= 1")
        return ModeName(name, "static", steps=int(steps))
    raise UsageError(
        f"unknown mode {name!r}; choose from {', '.join(REGISTRY)}, static-N, static-match[:MODE], schedule:PATH"
    )


def mode_config(name: str, base_steps: int, stats: dict | None, matched_steps: int | None = None) -> FASAConfig:
    """The controller configuration of a mode; ``matched_steps`` is the N a static-match mode measured."""
    mode = parse_mode(name)
    if mode.kind == "fixed":
        fields = {**REGISTRY[mode.family].build(stats), **dict(mode.options)}
        try:
            return FASAConfig(base_steps=base_steps, **fields)
        except ValueError as error:
            raise UsageError(f"{name}: {error}") from None
    if mode.kind == "static":
        return static_config(base_steps, mode.steps)
    if mode.kind == "schedule":
        return schedule_config(mode.schedule, base_steps)
    if matched_steps is None:
        raise ValueError(f"{name} runs at its target's measured mean steps; none was given")
    return static_config(base_steps, matched_steps)


def schedule_config(path: str, base_steps: int) -> FASAConfig:
    """The resolved configuration in a schedule file, refused (one line naming both) for another K."""
    from fasa.schedule_file import read_schedule

    schedule = read_schedule(path)
    if schedule.base_steps != base_steps:
        raise UsageError(f"{path} was tuned at K={schedule.base_steps}, not K={base_steps}")
    return schedule.config


def runnable_configs(
    names: tuple[str, ...] | list[str], base_steps: int, stats: dict | None, train_timesteps: int | None
) -> dict[str, FASAConfig]:
    """Each mode's config for a policy (a static-match one at a placeholder N of 1), refusing any that
    would sample more steps than the policy has train timesteps: fails before anything runs."""
    configs = {name: mode_config(name, base_steps, stats, matched_steps=1) for name in names}
    if train_timesteps is not None:
        if base_steps > train_timesteps:
            raise UsageError(f"--base-steps {base_steps} exceeds the policy's {train_timesteps} train timesteps")
        for name, config in configs.items():
            if config.max_steps > train_timesteps:
                raise UsageError(
                    f"{name} runs up to {config.max_steps} steps; the policy has {train_timesteps} train timesteps"
                )
    return configs


def check_modes(names: tuple[str, ...] | list[str]) -> None:
    """Every name parses, none twice, and each static-match has its target among them."""
    if not names:
        raise UsageError("--modes needs at least one mode")
    if len(set(names)) != len(names):
        raise UsageError(f"--modes lists a mode twice: {list(names)}")
    for name in names:
        mode = parse_mode(name)
        if mode.kind == "static-match" and mode.target not in names:
            raise UsageError(f"{name} needs {mode.target} among --modes")


def is_adaptive(name: str) -> bool:
    """Whether a mode's step count follows feedback (False for baseline and the static schedules)."""
    try:
        mode = parse_mode(name)
    except UsageError:
        return False
    return mode.kind == "fixed" and REGISTRY[mode.family].adaptive


def help_text() -> str:
    """The modes and the options of adaptive ones, for --help."""
    lines = [f"{mode.name}: {mode.description}" for mode in REGISTRY.values()]
    options = ", ".join(f"{key}= {meaning}" for key, (_, _, meaning) in OPTIONS.items())
    grammar = f"an adaptive MODE[option=value,...] sets its options ({options}), e.g. fasa-plus[min=3,s0=4]"
    return "; ".join([*lines, STATIC, STATIC_MATCH, SCHEDULE, grammar])


def short_label(mode: str) -> str:
    """A mode's name for progress lines and tables: a schedule by its folder's name (schedule:PickCube-v1-ddim-16)
    rather than its whole path; every other mode as it is."""
    from pathlib import Path

    path = parse_mode(mode).schedule
    if path is None:
        return mode
    where = Path(path)
    return f"{SCHEDULE_PREFIX}{(where.parent if where.name == 'schedule.json' else where).name}"


__all__ = [
    "short_label",
    "OPTIONS",
    "REGISTRY",
    "Mode",
    "ModeName",
    "check_modes",
    "help_text",
    "is_adaptive",
    "mode_config",
    "parse_mode",
    "runnable_configs",
    "schedule_config",
]


def check_schedule_modes(
    modes: tuple[str, ...] | list[str], sampler: str, base_steps: int, policy: str | Path, force: bool = False
) -> None:
    """Every ``schedule:PATH`` mode among ``modes`` is readable, tuned on this sampler and K, and (unless
    ``force``) for the weights in the checkpoint folder ``policy``; else a one-line UsageError."""
    from fasa.schedule_file import check_sampling, check_weights, folder_sha256, read_schedule

    paths = [parse_mode(m).schedule for m in modes if parse_mode(m).kind == "schedule"]
    digest = folder_sha256(policy) if paths and not force else None
    for path in paths:
        schedule = read_schedule(path)
        check_sampling(schedule, sampler, base_steps)
        if digest is not None:
            check_weights(schedule, digest, str(policy), force)
