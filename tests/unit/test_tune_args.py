"""`fasa tune`'s arguments: the candidates it resolves and the mistakes it refuses in one line (no simulator)."""

from __future__ import annotations

import pytest

from fasa.cli import main
from fasa.errors import UsageError
from fasa.eval.tune_args import TuneArgs, default_adaptive
from fasa.paths import find_policy

PICK = find_policy("PickCube-v1")
pytestmark = pytest.mark.skipif(PICK is None, reason="needs the shipped PickCube policy")


def test_the_default_candidates_are_every_static_n_and_fasa_plus_with_a_floor_and_the_probe(tmp_path):
    args = TuneArgs(task="PickCube-v1", policy=PICK, sampler="ddim", base_steps=16, out=tmp_path)
    assert args.candidates == (*(f"static-{n}" for n in range(1, 16)), "fasa-plus-probe[min=4]")
    assert args.eval_args().modes == ("baseline", *args.candidates)
    assert "--candidates" not in args.command() and "--sampler ddim --base-steps 16" in args.command()
    # the policy's own sampler and K when none is given (the U-Net's DDPM K=100): the floor follows K
    own = TuneArgs(task="PickCube-v1", policy=PICK, out=tmp_path)
    assert (own.sampler, own.base_steps) == ("ddpm", 100) and own.candidates[-1] == "fasa-plus-probe[min=25]"
    assert default_adaptive(16, "ddim", None, "fasa") == ()  # fasa-plus needs the policy's fasa_stats


def test_candidates_take_statics_and_any_adaptive_mode(tmp_path):
    args = TuneArgs(policy=PICK, sampler="ddim", base_steps=8, candidates=("statics", "fasa-plus[min=3]"), out=tmp_path)
    assert args.candidates == (*(f"static-{n}" for n in range(1, 8)), "fasa-plus[min=3]")
    assert "--candidates statics" not in args.command() and "'fasa-plus[min=3]'" in args.command()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"candidates": ("static-16",)}, "needs 1 <= N < K=16"),
        ({"candidates": ("baseline",)}, "static-N or an adaptive mode"),
        ({"candidates": ("static-match:fasa",)}, "static-N or an adaptive mode"),
        ({"candidates": ("sideways",)}, "unknown mode"),
        ({"margin": 30.0}, "--margin must be in"),
        ({"margin": 0.0}, "--margin must be in"),
        ({"max_pairs": 0}, "--max-pairs and --block"),
    ],
)
def test_mistakes_are_one_line_usage_errors(tmp_path, options, message):
    with pytest.raises(UsageError, match=message):
        TuneArgs(policy=PICK, sampler="ddim", base_steps=16, out=tmp_path, **options)


def test_the_command_line_prints_one_line(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        main(["tune", "--policy", str(PICK), "--sampler", "ddim", "--candidates", "static-40", "--out", str(tmp_path)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error:") and "\n" not in err
