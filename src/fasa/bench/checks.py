"""What every `fasa timing-costs` measurement shares: its option check and the machine line it records."""

from __future__ import annotations

from fasa.errors import UsageError


def at_least_one(**values: int) -> None:
    """One UsageError naming every option below 1 (as ``--flag-name``)."""
    bad = {name: value for name, value in values.items() if value < 1}
    if bad:
        flags = ", ".join(f"--{name.replace('_', '-')}" for name in bad)
        raise UsageError(f"{flags} must be >= 1, got {', '.join(map(str, bad.values()))}")


def machine_line() -> str:
    """The machine and CPU model a timing ran on (timings compare only on one CPU model)."""
    from fasa.provenance import cpu_model, machine

    return f"{machine()}, {cpu_model()}"


__all__ = ["at_least_one", "machine_line"]
