"""Each shipped or staged checkpoint that names its loss log (fasa ship's manifest `training_log`) ships a log of
the very training its manifest describes: every iteration logged up to the manifest's, the loss finite, and the
run's arguments beside it saying the same iterations, batch and recipe."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from fasa.policies.diffusion_policy.training import LOG_EVERY

ROOT = Path(__file__).resolve().parents[2]
MANIFESTS = sorted(
    p
    for pattern in ("checkpoints/*/manifest.json", "checkpoints/*/*/manifest.json")
    for p in ROOT.glob(pattern)
    if "training_log" in json.loads(p.read_text())
)


def test_the_retrained_checkpoints_name_their_loss_logs():
    named = {p.parent.relative_to(ROOT).as_posix() for p in MANIFESTS}
    assert {"checkpoints/PickCube-v1", "checkpoints/PushCube-v1", "checkpoints/StackCube-v1"} <= named


@pytest.mark.parametrize("manifest_path", MANIFESTS, ids=lambda p: p.parent.relative_to(ROOT).as_posix())
def test_the_loss_log_is_the_training_the_manifest_describes(manifest_path):
    manifest = json.loads(manifest_path.read_text())
    log = ROOT / manifest["training_log"]
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    # one line per LOG_EVERY steps, none twice, none missing (a resumed run's log reads as one run)
    assert [x["step"] for x in lines] == list(range(LOG_EVERY, manifest["iterations"] + 1, LOG_EVERY))
    assert all(math.isfinite(x["loss"]) for x in lines)
    assert lines[-1]["loss"] < lines[0]["loss"]  # it learned
    args = json.loads((log.parent / "args.json").read_text())
    assert (args["iterations"], args["batch_size"]) == (manifest["iterations"], manifest["batch_size"])
    assert f"--iterations {args['iterations']}" in manifest["commands"]["train"]
