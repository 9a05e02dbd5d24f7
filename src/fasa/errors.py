"""The one exception a user's mistake raises: the CLI prints its message as one line and exits 2."""

from __future__ import annotations


class UsageError(ValueError):
    """Bad input from the user (an unknown name, a missing file, an impossible option), not a bug."""


__all__ = ["UsageError"]
