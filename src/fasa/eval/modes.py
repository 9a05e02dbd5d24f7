"""The one registry of evaluation modes: a mode's name, what it means and how its config is built.

`fasa eval --modes`, `fasa bench`, `fasa report` and `--help` all read this table; a new
mode is one new entry. Three kinds of names:

- a fixed name (``baseline``, ``fasa``, ...): a controller configuration built from the
  policy's K and, for some, the MotionIndex statistics of its demonstrations;
- ``static-N``: every request at N steps (a fixed schedule below or above K);
- ``static-match`` / ``static-match:MODE``: a fixed schedule at MODE's measured mean step
  count (default MODE: fasa), run once MODE's episodes are done.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fasa.config import FASAConfig
from fasa.errors import UsageError


@dataclass(frozen=True)
class Mode:
    """One entry of the registry."""

    name: str
    description: str
    build: Callable[[int, dict | None], FASAConfig]
    """(K, the policy's fasa_stats or None) -> the controller configuration."""
    adaptive: bool = True
    """Whether the step count follows feedback (a static-match target must be adaptive)."""


def _needs_stats(name: str, stats: dict | None) -> dict:
    if not stats:
        raise UsageError(f"{name} needs the policy's fasa_stats (MotionIndex median/std of its demonstrations)")
    return stats


def _fasa_plus(k: int, stats: dict | None) -> FASAConfig:
    stats = _needs_stats("fasa-plus", stats)
    return FASAConfig(
        base_steps=k,
        contact_threshold=0.5,
        motion_center=stats["motion_median"],
        motion_scale=max(stats["motion_std"], 1e-3),
    )


def static_config(k: int, steps: int) -> FASAConfig:
    """Every request at ``steps``: the baseline controller with its ceiling moved to N."""
    return FASAConfig(base_steps=k, mode="baseline", min_steps=1, max_steps=steps)


REGISTRY: dict[str, Mode] = {
    mode.name: mode
    for mode in (
        Mode(
            "baseline",
            "the policy's fixed K steps on every request",
            lambda k, s: FASAConfig(k, mode="baseline"),
            adaptive=False,
        ),
        Mode("fasa", "the paper's formulas, literally (both adaptors)", lambda k, s: FASAConfig(k)),
        Mode(
            "fasa-plus",
            "fasa with a contact-aware force cosine (0.5 N) and the MotionIndex centred and scaled "
            "by the demonstrations' median and spread",
            _fasa_plus,
        ),
        Mode(
            "fasa-force-free",
            "fasa without the force signal (w_force = 0, the paper's LIBERO setting)",
            lambda k, s: FASAConfig(k, w_force=0.0),
        ),
        Mode(
            "range-only",
            "the range adaptor alone; samples at s_max (the paper's ablation)",
            lambda k, s: FASAConfig(k, mode="range_only"),
        ),
        Mode(
            "step-only",
            "the step adaptor alone; the bounds stay at their initial values",
            lambda k, s: FASAConfig(k, mode="step_only"),
        ),
    )
}
STATIC = "static-N: every request at N steps"
STATIC_MATCH = "static-match[:MODE]: a fixed schedule at MODE's measured mean steps (MODE default fasa), run after it"


@dataclass(frozen=True)
class ModeName:
    """A parsed mode name."""

    name: str
    kind: str
    """``fixed`` (a registry entry), ``static`` or ``static-match``."""
    steps: int | None = None
    """N of static-N."""
    target: str | None = None
    """MODE of static-match:MODE."""


def parse_mode(name: str) -> ModeName:
    """Validate a mode name (the only place mode names are parsed); a bad one is a UsageError."""
    if name in REGISTRY:
        return ModeName(name, "fixed")
    if name == "static-match" or name.startswith("static-match:"):
        target = name.split(":", 1)[1] if ":" in name else "fasa"
        entry = REGISTRY.get(target)
        if entry is None or not entry.adaptive:
            adaptive = [m for m, e in REGISTRY.items() if e.adaptive]
            raise UsageError(f"{name}: MODE must be one of {adaptive}, got {target!r}")
        return ModeName(name, "static-match", target=target)
    if name.startswith("static-"):
        steps = name.removeprefix("static-")
        if not steps.isdigit() or int(steps) < 1:
            raise UsageError(f"bad mode {name!r}: static-N needs an integer N >= 1")
        return ModeName(name, "static", steps=int(steps))
    raise UsageError(f"unknown mode {name!r}; choose from {', '.join(REGISTRY)}, static-N, static-match[:MODE]")


def mode_config(name: str, base_steps: int, stats: dict | None, matched_steps: int | None = None) -> FASAConfig:
    """The controller configuration of a mode; ``matched_steps`` is the N a static-match mode measured."""
    mode = parse_mode(name)
    if mode.kind == "fixed":
        return REGISTRY[name].build(base_steps, stats)
    if mode.kind == "static":
        return static_config(base_steps, mode.steps)
    if matched_steps is None:
        raise ValueError(f"{name} runs at its target's measured mean steps; none was given")
    return static_config(base_steps, matched_steps)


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
    return name in REGISTRY and REGISTRY[name].adaptive


def help_text() -> str:
    """The modes, one per line, for --help."""
    lines = [f"{mode.name}: {mode.description}" for mode in REGISTRY.values()]
    return "; ".join([*lines, STATIC, STATIC_MATCH])


__all__ = ["REGISTRY", "Mode", "ModeName", "check_modes", "help_text", "is_adaptive", "mode_config", "parse_mode"]
