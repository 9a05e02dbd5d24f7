"""The README's Python blocks run as written (those that need LeRobot or a running server run in their own lanes)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
LANES = {
    "lerobot": "needs LeRobot's venv (tests/lerobot_venv/test_adapter_lerobot.py runs the adapter)",
    "openpi_client": "needs a running fasa serve (tests/unit/test_serve_*.py run it)",
}


def lane(block: str) -> str | None:
    return next(
        (why for name, why in LANES.items() if re.search(rf"^\s*from {name}|^\s*import {name}", block, re.M)), None
    )


def test_the_readme_has_python_blocks():
    assert BLOCKS and any(lane(b) is None for b in BLOCKS)


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_a_readme_block_runs_as_written(index, tmp_path):
    block = BLOCKS[index]
    why = lane(block)
    if why is not None:
        pytest.skip(why)
    script = tmp_path / f"block{index}.py"
    script.write_text(block)
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
