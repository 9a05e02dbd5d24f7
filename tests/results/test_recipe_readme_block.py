"""The README's retrained-policy tables are what scripts/recipe_factors.py renders from the committed summaries."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _recipe_factors():
    spec = importlib.util.spec_from_file_location("recipe_factors", ROOT / "scripts" / "recipe_factors.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_block_is_regenerated_not_hand_copied():
    module = _recipe_factors()
    here = os.getcwd()
    os.chdir(ROOT)  # the summaries are named relative to the checkout
    try:
        brief = "\n".join(module.retrain_brief())
    finally:
        os.chdir(here)
    readme = (ROOT / "README.md").read_text()
    block = readme.split(module.README_BEGIN)[1].split(module.README_END)[0].strip()
    assert block == brief.strip()
    # every shipped retrained policy is listed where it ships
    for name in ("PickCube-v1", "PushCube-v1", "StackCube-v1", "PickCube-v1-flow", "PushCube-v1-flow"):
        assert f"`checkpoints/{name}`" in block
