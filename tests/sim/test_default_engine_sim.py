"""A run without --engine samples on the fastest engine this machine has and records it by name, so that naming
that engine reproduces its episodes bit for bit (the shipped PickCube U-Net in the real simulator)."""

from __future__ import annotations

import json

import pytest

from fasa.cli import main
from fasa.eval.default_engine import measured_fastest
from fasa.paths import find_policy

pytestmark = pytest.mark.sim
PICK = find_policy("PickCube-v1")


def lines(folder) -> list[dict]:
    return [json.loads(x) for x in (folder / "episodes.jsonl").read_text().splitlines()]


@pytest.mark.skipif(PICK is None, reason="needs the shipped PickCube policy")
def test_the_default_engine_is_the_measured_fastest_recorded_by_name(maniskill, tmp_path):
    argv = ["eval", "--task", "PickCube-v1", "--policy", str(PICK), "--sampler", "ddim", "--base-steps", "16",
            "--modes", "baseline", "static-4", "--episodes", "1", "--max-episode-steps", "16"]  # fmt: skip
    main([*argv, "--out", str(tmp_path / "default")])
    run = json.loads((tmp_path / "default" / "run.json").read_text())
    fastest = measured_fastest(PICK, "ddim", 16)
    assert run["engine"] == fastest and fastest in ("traced", "onnxruntime", "openvino")
    default = lines(tmp_path / "default")
    assert {x["engine"] for x in default} == {fastest}

    main([*argv, "--engine", fastest, "--out", str(tmp_path / "named")])
    named = lines(tmp_path / "named")
    for a, b in zip(default, named, strict=True):
        assert (a["success"], a["env_steps"], a["steps"], a["motion_index"]) == (
            b["success"], b["env_steps"], b["steps"], b["motion_index"]
        )  # fmt: skip
