import pytest

from fasa.cli import main


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for command in ("bench", "data", "train", "eval", "ship", "timing"):
        assert command in out


def test_bench_synthetic_prints_a_schedule(capsys):
    main(["bench", "--synthetic", "--base-steps", "20"])
    out = capsys.readouterr().out
    assert "K = 20" in out and "step ratio vs K" in out
    assert out.strip().splitlines()[-1].split()[-1] == "1.00"  # the baseline column


@pytest.mark.parametrize(
    ("modes", "message"),
    [(["baseline", "turbo"], "unknown mode 'turbo'"), (["baseline", "static-match:fasa-plus"], "needs fasa-plus")],
)
def test_eval_rejects_bad_modes_with_a_clear_message(modes, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--modes", *modes])
    assert exit_info.value.code == 2
    assert message in " ".join(capsys.readouterr().err.split()).replace("│", "")
