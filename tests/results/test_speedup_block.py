"""The README's headline block is the table lab/speedup.py makes of the committed results/speedup/speedup.json,
and every row is a confirmed schedule measured against its own reference budget."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RESULT = ROOT / "results/speedup/speedup.json"
pytestmark = pytest.mark.skipif(not RESULT.is_file(), reason="no committed speedup measurement")


def test_the_readme_block_is_the_table_of_the_committed_measurement():
    import lab.speedup as speedup

    begin, end = f"<!-- fasa report {speedup.BLOCK}: begin -->", f"<!-- fasa report {speedup.BLOCK}: end -->"
    readme = (ROOT / "README.md").read_text()
    assert readme.split(begin)[1].split(end)[0].strip() == speedup.table(json.loads(RESULT.read_text())).strip()


def test_every_row_is_a_confirmed_schedule_with_its_factors():
    from fasa.schedule_file import read_schedule

    for row in json.loads(RESULT.read_text())["rows"]:
        schedule = read_schedule(ROOT / row["schedule"])
        assert schedule.confirmed and schedule.mode == row["mode"]
        assert row["reference"] == f"{schedule.sampler}-{schedule.base_steps}"
        assert row["step_ratio"] == schedule.base_steps / schedule.config.max_steps
        assert row["compound"] == pytest.approx(row["request_ms"]["today"] / row["request_ms"]["fasa"])
        assert row["confirmation"] == schedule.data["confirmation"]["attempts"][-1]
