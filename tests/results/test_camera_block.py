"""docs/reproduction.md's camera block is what `python -m fasa.reporting.camera` writes from the committed files."""

import json
from pathlib import Path

from fasa.reporting.camera import BLOCK, RUNS, camera_block
from fasa.reporting.pages import markers

ROOT = Path(__file__).resolve().parents[2]


def test_the_committed_camera_block_recomputes():
    begin, end = markers(BLOCK)
    page = (ROOT / "docs" / "reproduction.md").read_text()
    committed = page.split(begin, 1)[1].split(end, 1)[0].strip()
    assert committed == camera_block(ROOT).strip()


def test_each_run_row_quotes_its_summary():
    block = camera_block(ROOT)
    for run in RUNS:
        row = json.loads((ROOT / run.evaluation / "summary.json").read_text())["modes"]["baseline"]
        line = next(line for line in block.splitlines() if f"../{run.train})" in line)
        assert f"{100 * row['success_rate']:.0f} % ({row['episodes']} episodes" in line
