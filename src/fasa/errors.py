"""The one exception a user's mistake raises: the CLI prints its message as one line and exits 2."""

from __future__ import annotations


class UsageError(Exception):
    """Bad input from the user (an unknown name, a missing file, an impossible option), not a bug.

    Not a ValueError on purpose: tyro turns a ValueError raised while it builds the arguments
    into a boxed parser message, while this one reaches `fasa`'s main and prints as one line.
    """


class CheckpointError(UsageError, ValueError):
    """A checkpoint file is missing, truncated, foreign or inconsistent."""


__all__ = ["CheckpointError", "UsageError"]
