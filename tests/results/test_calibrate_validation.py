"""calibrate's safe end uses the tolerance its committed validation chose on the fit split."""

import json
from pathlib import Path

from fasa.eval.calibrate import SAFE_TOLERANCE

ROOT = Path(__file__).resolve().parents[2]


def test_the_safe_tolerance_is_the_one_the_validation_chose_on_the_fit_split():
    validation = json.loads((ROOT / "results" / "calibrate" / "validation.json").read_text())
    chosen = validation["statistics"]["mean_upper95"]["tolerance_chosen_on_fit"]
    assert chosen == SAFE_TOLERANCE, (
        f"SAFE_TOLERANCE is {SAFE_TOLERANCE}, the validation chose {chosen}: "
        "set fasa.eval.calibrate.recommend.SAFE_TOLERANCE to it and re-run the calibrations"
    )


def test_every_committed_calibration_recommends_its_safe_end_at_that_tolerance():
    from fasa.eval.calibrate import safe_end

    for path in sorted((ROOT / "results" / "calibrate").glob("*/calibration.json")):
        calibration = json.loads(path.read_text())
        if "range" not in calibration:
            continue  # written before calibrate reported a range
        expected = safe_end(calibration["candidates"], calibration["base_steps"])
        assert calibration["range"]["safe"]["candidate"] == expected["candidate"], path
