"""Training's bookkeeping that needs no simulator: resuming only what can be resumed."""

import json
from pathlib import Path

import pytest

from fasa.train import TrainArgs, _check_resumable


def write_args(run: Path, args: TrainArgs, drop: tuple[str, ...] = ()) -> None:
    run.mkdir(parents=True, exist_ok=True)
    values = {k: v for k, v in args.to_json().items() if k not in drop}
    (run / "args.json").write_text(json.dumps(values))


def test_a_run_resumes_longer_but_not_with_other_settings(tmp_path):
    first = TrainArgs(obs_mode="rgb", vision_feature_dim=64, iterations=100)
    write_args(tmp_path, first)
    _check_resumable(tmp_path, TrainArgs(obs_mode="rgb", vision_feature_dim=64, iterations=500, threads=2))
    other = TrainArgs(obs_mode="rgb", vision_feature_dim=64, encoder_keypoints=32, from_state_policy=Path("ck/P"))
    with pytest.raises(
        ValueError, match=r"other settings \(encoder_keypoints 0 -> 32; from_state_policy None -> 'ck/P'\)"
    ):
        _check_resumable(tmp_path, other)


def test_settings_older_runs_lacked_count_as_their_defaults(tmp_path):
    write_args(tmp_path, TrainArgs(obs_mode="rgb"), drop=("encoder_keypoints", "from_state_policy"))
    _check_resumable(tmp_path, TrainArgs(obs_mode="rgb"))
    with pytest.raises(ValueError, match="encoder_keypoints 0 -> 8"):
        _check_resumable(tmp_path, TrainArgs(obs_mode="rgb", encoder_keypoints=8))
