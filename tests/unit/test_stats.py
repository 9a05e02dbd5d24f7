import pytest

from fasa.stats import paired_difference, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_paired_difference():
    same = paired_difference([True, False, True], [True, False, True])
    assert same["mean"] == 0.0 and same["ci95"] == [0.0, 0.0]
    better = paired_difference([True] * 8 + [False] * 2, [True] * 5 + [False] * 5)
    assert better["mean"] == pytest.approx(0.3) and better["ci95"][0] < 0.3 < better["ci95"][1]
    with pytest.raises(ValueError):
        paired_difference([True], [True, False])
