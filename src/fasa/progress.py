"""Progress on long work: tqdm's bar on a terminal; elsewhere (CI, a log file, ``nohup``) one plain line every
few seconds, where a bar's redraws would pile up as one long line per update."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

LINE_EVERY_S = 10.0
"""Seconds between two lines off a terminal."""


class LineProgress:
    """The part of tqdm's interface the commands use, printed as one line at most every ``every`` seconds."""

    def __init__(
        self,
        total: int | None = None,
        initial: int = 0,
        desc: str = "",
        unit: str = "it",
        file: TextIO | None = None,
        every: float = LINE_EVERY_S,
    ) -> None:
        self.total, self.n, self.desc, self.unit = total, initial, desc, unit
        self.file, self.every = file or sys.stderr, every
        self.postfix = ""
        self._started = self._last = time.monotonic()
        self._initial = initial

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.every:
            self._last = now
            self._print(now)

    def set_description(self, desc: str, refresh: bool = True) -> None:
        self.desc = desc

    def set_postfix(self, ordered_dict: dict | None = None, refresh: bool = True, **values: Any) -> None:
        values = {**(ordered_dict or {}), **values}
        self.postfix = ", ".join(f"{key}={value}" for key, value in values.items())

    def _print(self, now: float) -> None:
        done = self.n - self._initial
        rate = done / max(now - self._started, 1e-9)
        total = f"/{self.total}" if self.total else ""
        left = ""
        if self.total and rate > 0:
            left = f", {max(self.total - self.n, 0) / rate / 60:.1f} min left"
        extra = f" [{self.postfix}]" if self.postfix else ""
        print(f"{self.desc}: {self.n}{total} {self.unit} ({rate:.2f} {self.unit}/s{left}){extra}", file=self.file)
        self.file.flush()

    def close(self) -> None:
        self._print(time.monotonic())

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress(total: int | None = None, initial: int = 0, desc: str = "", unit: str = "it", **options: Any) -> Any:
    """A progress bar: tqdm's on a terminal, a :class:`LineProgress` elsewhere (``disable=True``: tqdm's silent
    one)."""
    from tqdm import tqdm

    if options.get("disable") or sys.stderr.isatty():
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, **options)
    return LineProgress(total=total, initial=initial, desc=desc, unit=unit)


__all__ = ["LINE_EVERY_S", "LineProgress", "progress"]
