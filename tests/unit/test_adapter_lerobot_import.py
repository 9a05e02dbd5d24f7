"""fasa.adapters.lerobot where lerobot is not installed (the main .venv): importing it is fine and light,
building a wrapper names the command that makes LeRobot's venv. The adapter itself is tested against the
real package in .venv-lerobot (tests/lerobot_venv/test_adapter_lerobot.py, `make test-lerobot`)."""

import importlib.util
import subprocess
import sys

import pytest


def test_the_adapter_imports_without_lerobot_or_torch():
    code = "import sys, fasa.adapters.lerobot; print(sorted(m for m in ('torch', 'lerobot') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_building_a_wrapper_without_lerobot_names_make_lerobot():
    if importlib.util.find_spec("lerobot") is not None:
        pytest.skip("lerobot is installed here: tests/lerobot_venv/test_adapter_lerobot.py covers the adapter")
    from fasa.adapters.lerobot import FASALeRobotPolicy

    with pytest.raises(ImportError, match="run `make lerobot`"):
        FASALeRobotPolicy(object())
