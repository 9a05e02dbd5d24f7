"""The docs' generated blocks that the lab writes from committed JSON are current (`make regen` rewrites them)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def block_text(page: Path, name: str) -> str:
    begin, end = f"<!-- fasa report {name}: begin -->", f"<!-- fasa report {name}: end -->"
    return page.read_text().split(begin)[1].split(end)[0].strip()


def test_the_confirmation_power_block_is_its_committed_simulation():
    import lab.confirmation_power as power

    result = json.loads((ROOT / power.OUT).read_text())
    assert block_text(ROOT / "docs/tuning.md", power.BLOCK) == power.table(result).strip()
    # the test it simulates is the confirmation's own: a true loss well past the margin is rarely confirmed
    far = [r["confirm_rate"] for r in result["rows"] if r["loss_points"] == 8]
    assert max(rate for rate in far if rate == rate) <= 0.05  # NaN: a loss the discordant share cannot hold


@pytest.mark.skipif(not (ROOT / "results/async/report.json").is_file(), reason="no committed async report")
def test_the_async_block_is_its_committed_report():
    import lab.async_report as report

    result = json.loads((ROOT / "results/async/report.json").read_text())
    assert block_text(ROOT / "docs/async.md", report.BLOCK) == report.table(result).strip()
