"""The paper's printed rows (citations, not measurements), read from the data file ``paper_rows.json``.

The numbers live in data so that correcting a citation or adding a table's row touches no code; the
file is checked field by field, and a malformed one is a one-line error naming the file, row and field.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from fasa.errors import UsageError
from fasa.modes import parse_mode

PAPER_ROWS_FILE = "paper_rows.json"


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's results, as the paper prints it (a citation, not a measurement)."""

    title: str
    """What the row's policy is, for the report's heading (an RDT-style transformer, ...)."""
    label: str
    setting: str
    mode: str
    """The FASA mode of the row (Table 3's Evo-1 row is vision-only: fasa-force-free)."""
    baseline_steps: int
    baseline_success: float
    fasa_success: float
    fasa_steps: float | None
    speedup: float | None


_FIELDS = tuple(f.name for f in dataclasses.fields(PaperRow))


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_row(where: str, row: object) -> PaperRow:
    if not isinstance(row, dict):
        raise UsageError(f"{where} must be an object of {', '.join(_FIELDS)}, got {type(row).__name__}")
    missing = [f for f in _FIELDS if f not in row]
    unknown = sorted(set(row) - set(_FIELDS))
    if missing or unknown:
        raise UsageError(f"{where}: missing fields {missing}, unknown fields {unknown} (it takes {', '.join(_FIELDS)})")
    for name in ("title", "label", "setting", "mode"):
        if not isinstance(row[name], str) or not row[name]:
            raise UsageError(f"{where}: {name} must be a non-empty string, got {row[name]!r}")
    steps = row["baseline_steps"]
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise UsageError(f"{where}: baseline_steps must be an integer >= 1, got {row['baseline_steps']!r}")
    for name in ("baseline_success", "fasa_success"):
        if not _number(row[name]) or not 0 <= row[name] <= 100:
            raise UsageError(f"{where}: {name} must be a success % in [0, 100], got {row[name]!r}")
    for name in ("fasa_steps", "speedup"):
        if row[name] is not None and (not _number(row[name]) or row[name] <= 0):
            raise UsageError(f"{where}: {name} must be a number > 0 or null, got {row[name]!r}")
    try:
        parse_mode(row["mode"])
    except UsageError as error:
        raise UsageError(f"{where}: mode: {error}") from None
    return PaperRow(**row)


def load_paper_rows(path: Path | None = None) -> dict[str, PaperRow]:
    """The rows of ``path`` (default: the shipped ``paper_rows.json``) by sampler, in the file's order."""
    source = resources.files("fasa.reporting").joinpath(PAPER_ROWS_FILE) if path is None else Path(path)
    try:
        data = json.loads(source.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{source}: file not found (the paper's rows)") from None
    except json.JSONDecodeError as error:
        raise UsageError(f"{source}: not JSON ({error.msg}, line {error.lineno} column {error.colno})") from None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), dict) or not data["rows"]:
        raise UsageError(f"{source}: needs a non-empty object 'rows' of sampler -> row")
    return {sampler: _check_row(f"{source}: row {sampler!r}", row) for sampler, row in data["rows"].items()}


@functools.cache
def paper_rows() -> dict[str, PaperRow]:
    """The shipped rows, read once per process."""
    return load_paper_rows()
