"""Result files that never lose a line or tear: atomic JSON, append-only JSON lines (no torch)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from fasa.errors import UsageError


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON to a temporary file first, so a kill never leaves a half-written file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as file:
        file.write(json.dumps(data, indent=2) + "\n")
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)


def read_json_object(path: Path) -> dict:
    """A JSON file holding one object; a missing, unreadable or other file is a one-line UsageError."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: file not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UsageError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise UsageError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


class CorruptLinesError(UsageError):
    """A JSON-lines file holds a bad line that is not the last one (more than a kill can explain)."""


def read_json_lines(path: Path) -> tuple[list[dict], bool]:
    """The records of a JSON-lines file, and whether its last line was torn.

    Only the last line may be torn (a process killed mid-write); that one is dropped. A bad
    line anywhere else means the file was damaged some other way: :class:`CorruptLinesError`
    names the file and line, and the file is not touched.
    """
    path = Path(path)
    if not path.exists():
        return [], False
    raw = path.read_text()
    rows = raw.split("\n")
    if rows and rows[-1] == "":
        rows.pop()  # the newline that ends the last complete record
    if rows and not raw.endswith("\n"):
        # a last line without its newline was cut by a kill, even where the cut left valid JSON
        # (the next append would glue onto it): it is torn
        *rows, _ = rows
        torn = True
    else:
        torn = False
    records = []
    for number, row in enumerate(rows, start=1):
        try:
            record = json.loads(row)
            if not isinstance(record, dict):
                raise ValueError(f"expected a JSON object, got {type(record).__name__}")
        except ValueError as error:
            message = f"{path}, line {number}: not a JSON record ({error}); the file was left as it is"
            raise CorruptLinesError(message) from None
        records.append(record)
    return records, torn


def drop_torn_tail(path: Path, records: list[dict]) -> None:
    """Rewrite ``path`` atomically as exactly ``records`` (a torn tail, or lines to drop, left out)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(record) + "\n" for record in records))
    os.replace(tmp, path)


def append_json_line(file, record: dict) -> None:
    """Append one record as one line and push it to disk, so a kill loses at most this line."""
    file.write(json.dumps(record) + "\n")
    file.flush()
    os.fsync(file.fileno())


__all__ = [
    "CorruptLinesError",
    "append_json_line",
    "drop_torn_tail",
    "read_json_lines",
    "read_json_object",
    "write_json_atomic",
]


def weights_digest(folder: Path) -> str | None:
    """``sha256:`` and the first 16 hex digits of the hash of a policy folder's ``*.safetensors`` files
    (in name order): which weights a run measured. None where the folder holds none (a policy built in code)."""
    import hashlib

    files = sorted(Path(folder).glob("*.safetensors"))
    if not files:
        return None
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode() + b"\0")
        with path.open("rb") as file:
            for block in iter(lambda: file.read(1 << 20), b""):
                digest.update(block)
    return f"sha256:{digest.hexdigest()[:16]}"
