"""`fasa report`'s arguments, checked before any run folder is read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from fasa.errors import UsageError
from fasa.modes import parse_mode
from fasa.reporting.pages import check_block


@dataclass(frozen=True)
class ReportArgs:
    """Render Markdown tables and PNG plots from `fasa eval` result folders."""

    dirs: tyro.conf.Positional[tuple[Path, ...]]
    """Result folders of `fasa eval` (one per task and sampler)."""
    out: Path = Path("results/report")
    mode: str = "fasa"
    """Mode whose episode the Fig. 3 plot shows."""
    episode: int = 0
    """Episode index the Fig. 3 plot shows."""
    readme: Path | None = None
    """Also write the headline tables (success and speedup per sampler) into this Markdown
    file, between the lines `<!-- fasa report: begin -->` and `<!-- fasa report: end -->`."""
    doc: Path | None = None
    """Also write the whole report (every run's table, verdicts and plots) between the same
    markers of this Markdown file (the reproduction document, docs/reproduction.md)."""
    block: str | None = None
    """Fill the block named NAME instead, between `<!-- fasa report NAME: begin -->` and
    `<!-- fasa report NAME: end -->` (one document can hold several reports, e.g. metaworld)."""

    def __post_init__(self) -> None:
        if not self.dirs:
            raise UsageError("fasa report needs at least one result folder of `fasa eval`")
        if self.episode < 0:
            raise UsageError(f"--episode must be >= 0, got {self.episode}")
        parse_mode(self.mode)
        if self.block is not None and not self.block.replace("-", "").isalnum():
            raise UsageError(f"--block must be letters, digits and dashes, got {self.block!r}")
        for document in (self.readme, self.doc):
            if document is not None:
                check_block(Path(document), self.block)
