"""`summarize()` against numbers computed by hand, and the edge cases of `fasa.stats`.

The hand-made run has 3 modes x 4 episodes whose episodes make different numbers of requests, so
that pooling the requests (what a summary does) and averaging per-episode means give different
numbers; the tests assert the pooled ones.
"""

import math

import pytest

from fasa.eval.summary import summarize
from fasa.stats import paired_difference, wilson_interval

Z = 1.959963984540054


def line(mode, episode, success, steps, latency, controller=None, encode=None, static_steps=None):
    """One episodes.jsonl line; per-request lists all as long as ``steps``."""
    n = len(steps)
    out = {
        "mode": mode,
        "episode": episode,
        "seed": 100 + episode,
        "success": success,
        "env_steps": 10 * n,
        "steps": steps,
        "latency_ms": latency,
        "controller_us": controller if controller is not None else [100.0] * n,
        "s_min": [2.0] * n,
        "s_max": [8.0] * n,
        "motion_index": [1.0] * n,
        "delta_vision": [None] + [-0.5] * (n - 1),
        "delta_force": [None] + [-0.0] * (n - 1),
        "force_norm": [0.0] * n,
        "fallbacks": 0,
        "static_steps": static_steps,
        "traced": False,
    }
    if encode is not None:
        out["encode_ms"] = encode
    return out


BASELINE = [  # K = 8; 2, 3, 1, 4 requests; success T F T T
    line("baseline", 0, True, [8, 8], [40.0, 44.0]),
    line("baseline", 1, False, [8, 8, 8], [41.0, 39.0, 40.0]),
    line("baseline", 2, True, [8], [50.0]),
    line("baseline", 3, True, [8, 8, 8, 8], [42.0, 38.0, 40.0, 44.0]),
]
FASA = [  # 1, 4, 2, 3 requests; success T T F T
    line("fasa", 0, True, [4], [20.0], controller=[5.0], encode=[1.0]),
    line("fasa", 1, True, [2, 6, 8, 4], [10.0, 30.0, 40.0, 20.0], controller=[1.0, 2.0, 3.0, 4.0], encode=[2.0] * 4),
    line("fasa", 2, False, [3, 5], [15.0, 25.0], controller=[9.0, 8.0], encode=[3.0] * 2),
    line("fasa", 3, True, [8, 8, 2], [40.0, 45.0, 10.0], controller=[7.0, 6.0, 10.0], encode=[4.0] * 3),
]
STATIC = [  # N = 5; 3, 1, 2, 2 requests; success F F F T
    line("static-match", 0, False, [5, 5, 5], [25.0, 26.0, 27.0], static_steps=5),
    line("static-match", 1, False, [5], [30.0], static_steps=5),
    line("static-match", 2, False, [5, 5], [24.0, 28.0], static_steps=5),
    line("static-match", 3, True, [5, 5], [25.0, 25.0], static_steps=5),
]
RUN = {
    "task": "PickCube-v1",
    "policy": "checkpoints/PickCube-v1",
    "sampler": "ddim",
    "base_steps": 8,
    "episodes": 4,
    "seed": 100,
    # range-only has no lines: skipped; the summary's order is this one, not the lines'
    "modes": ["fasa", "static-match", "range-only", "baseline"],
    "machine": "test box",
}


def shuffled(lines):
    """The lines in the order parallel workers might append them (modes interleaved, episodes unsorted)."""
    return [lines[i] for i in (7, 2, 11, 0, 5, 9, 3, 10, 1, 6, 8, 4)]


@pytest.fixture
def summary():
    return summarize(shuffled(BASELINE + FASA + STATIC), RUN)


def wilson_by_hand(k, n):
    """The Wilson score interval in its (k + z²/2) / (n + z²) form."""
    z2 = Z * Z
    centre = (k + z2 / 2) / (n + z2)
    half = Z * math.sqrt(n) / (n + z2) * math.sqrt((k / n) * (1 - k / n) + z2 / (4 * n))
    return [centre - half, centre + half]


def test_run_fields_are_carried_and_modes_follow_the_request_order(summary):
    assert {k: summary[k] for k in ("task", "policy", "sampler", "base_steps", "episodes", "seed", "machine")} == {
        "task": "PickCube-v1",
        "policy": "checkpoints/PickCube-v1",
        "sampler": "ddim",
        "base_steps": 8,
        "episodes": 4,
        "seed": 100,
        "machine": "test box",
    }
    assert list(summary["modes"]) == ["fasa", "static-match", "baseline"]  # range-only: no lines, skipped
    assert summarize(BASELINE, {k: v for k, v in RUN.items() if k != "machine"})["machine"] is None


def test_success_rate_and_its_wilson_interval(summary):
    m = summary["modes"]
    assert [m[x]["success_rate"] for x in ("baseline", "fasa", "static-match")] == [0.75, 0.75, 0.25]
    assert [m[x]["episodes"] for x in ("baseline", "fasa", "static-match")] == [4, 4, 4]
    assert m["fasa"]["success_ci95"] == pytest.approx(wilson_by_hand(3, 4), rel=1e-12)
    assert m["static-match"]["success_ci95"] == pytest.approx(wilson_by_hand(1, 4), rel=1e-12)
    # the published Wilson 95 % interval of 3/4
    assert m["baseline"]["success_ci95"] == pytest.approx([0.3006, 0.9544], abs=1e-4)


def test_wilson_interval_at_none_and_all_successes():
    lines = [line("baseline", i, True, [8], [40.0]) for i in range(5)]
    lines += [line("fasa", i, False, [4], [20.0]) for i in range(5)]
    m = summarize(lines, RUN)["modes"]
    z2 = Z * Z
    assert m["baseline"]["success_rate"] == 1.0 and m["fasa"]["success_rate"] == 0.0
    assert m["baseline"]["success_ci95"] == pytest.approx([5 / (5 + z2), 1.0], abs=1e-12)
    assert m["fasa"]["success_ci95"] == pytest.approx([0.0, z2 / (5 + z2)], abs=1e-12)
    assert m["baseline"]["success_ci95"][1] <= 1.0 and m["fasa"]["success_ci95"][0] >= 0.0
    # every pair lost: a difference of exactly -1 with no spread
    assert m["fasa"]["success_diff_vs_baseline"] == {"mean": -1.0, "ci95": [-1.0, -1.0], "pairs": 5}


def test_paired_difference_vs_baseline(summary):
    m = summary["modes"]
    assert "success_diff_vs_baseline" not in m["baseline"]
    # fasa T T F T against baseline T F T T: d = 0, +1, -1, 0; mean 0, sample std sqrt(2/3)
    half = Z * math.sqrt(2 / 3) / math.sqrt(4)
    diff = m["fasa"]["success_diff_vs_baseline"]
    assert diff["pairs"] == 4 and diff["mean"] == 0.0
    assert diff["ci95"] == pytest.approx([-half, half], rel=1e-12)
    # static F F F T against baseline T F T T: d = -1, 0, -1, 0; mean -0.5, sample std sqrt(1/3)
    half = Z * math.sqrt(1 / 3) / math.sqrt(4)
    diff = m["static-match"]["success_diff_vs_baseline"]
    assert diff["pairs"] == 4 and diff["mean"] == pytest.approx(-0.5)
    assert -0.5 - half < -1  # the normal interval reaches past what a difference of successes can be: clipped
    assert diff["ci95"] == pytest.approx([-1.0, -0.5 + half], rel=1e-12)


def test_paired_difference_uses_only_the_episodes_both_modes_ran():
    # fasa lacks episode 3: pairs 0..2, d = 0, +1, -1; mean 0, sample std 1
    m = summarize(BASELINE + FASA[:3], RUN)["modes"]
    diff = m["fasa"]["success_diff_vs_baseline"]
    assert diff["pairs"] == 3 and diff["mean"] == 0.0
    assert Z / math.sqrt(3) > 1 and diff["ci95"] == [-1.0, 1.0]  # clipped to the range of a difference
    assert m["fasa"]["episodes"] == 3 and m["fasa"]["success_rate"] == pytest.approx(2 / 3)


def test_speedup_and_step_ratio_pool_requests_not_episodes(summary):
    m = summary["modes"]
    base_latency = 418.0 / 10  # 10 baseline requests
    fasa_latency, static_latency = 255.0 / 10, 210.0 / 8
    # the fixture separates the two ways of averaging
    per_episode = (42.0 + 40.0 + 50.0 + 41.0) / 4 / ((20.0 + 25.0 + 20.0 + 95.0 / 3) / 4)
    assert per_episode != pytest.approx(base_latency / fasa_latency, rel=1e-3)
    assert m["fasa"]["speedup"] == pytest.approx(base_latency / fasa_latency, rel=1e-12)
    assert m["static-match"]["speedup"] == pytest.approx(base_latency / static_latency, rel=1e-12)
    assert m["baseline"]["speedup"] == pytest.approx(1.0)
    # fasa: 50 steps over 10 requests (the per-episode means 4, 5, 4, 6 would give 4.75)
    assert m["fasa"]["mean_steps"] == pytest.approx(5.0)
    assert m["fasa"]["step_ratio"] == pytest.approx(8 / 5.0, rel=1e-12)
    assert m["static-match"]["step_ratio"] == pytest.approx(8 / 5.0, rel=1e-12)
    assert m["baseline"]["step_ratio"] == pytest.approx(1.0)


def test_latency_steps_and_requests(summary):
    m = summary["modes"]
    assert m["baseline"]["latency_ms"] == pytest.approx({"mean": 41.8, "median": 40.5, "p95": 47.3}, rel=1e-12)
    assert m["fasa"]["latency_ms"] == pytest.approx({"mean": 25.5, "median": 22.5, "p95": 42.75}, rel=1e-12)
    assert m["static-match"]["latency_ms"] == pytest.approx({"mean": 26.25, "median": 25.5, "p95": 29.3}, rel=1e-12)
    assert [m[x]["requests"] for x in ("baseline", "fasa", "static-match")] == [10, 10, 8]
    assert [m[x]["mean_steps"] for x in ("baseline", "fasa", "static-match")] == pytest.approx([8.0, 5.0, 5.0])
    # fasa's pooled steps 2 2 3 4 4 | 5 6 8 8 8
    assert [m[x]["median_steps"] for x in ("baseline", "fasa", "static-match")] == [8.0, 4.5, 5.0]


def test_controller_and_encode_times_are_pooled_medians(summary):
    m = summary["modes"]
    # fasa's controller times 1..10 pooled (per-episode medians would give 6)
    assert m["fasa"]["controller_us"] == pytest.approx(5.5)
    assert m["baseline"]["controller_us"] == pytest.approx(100.0)
    # 1 2 2 2 2 | 3 3 4 4 4; lines without encode_ms (older runs) have none
    assert m["fasa"]["encode_ms"] == pytest.approx(2.5)
    assert m["baseline"]["encode_ms"] is None and m["static-match"]["encode_ms"] is None


def test_static_steps_are_carried_only_where_the_lines_have_them(summary):
    m = summary["modes"]
    assert m["static-match"]["static_steps"] == 5
    assert "static_steps" not in m["fasa"] and "static_steps" not in m["baseline"]


def test_without_baseline_lines_there_is_no_speedup_or_paired_difference():
    m = summarize(FASA + STATIC, RUN)["modes"]
    assert list(m) == ["fasa", "static-match"]
    for mode in m.values():
        assert mode["speedup"] is None and mode["step_ratio"] is None
        assert "success_diff_vs_baseline" not in mode
    assert m["fasa"]["latency_ms"]["mean"] == pytest.approx(25.5)


def test_summary_does_not_depend_on_the_order_of_the_lines():
    assert summarize(shuffled(BASELINE + FASA + STATIC), RUN) == summarize(BASELINE + FASA + STATIC, RUN)


# fasa.stats edge cases that tests/unit/test_stats.py does not cover


def test_wilson_interval_of_no_trials_is_everything():
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_interval_matches_the_closed_form_and_is_symmetric():
    for k, n in ((1, 3), (7, 30), (29, 30)):
        assert list(wilson_interval(k, n)) == pytest.approx(wilson_by_hand(k, n), rel=1e-12)
        lo, hi = wilson_interval(k, n)
        mirror_lo, mirror_hi = wilson_interval(n - k, n)
        assert lo == pytest.approx(1 - mirror_hi, abs=1e-12) and hi == pytest.approx(1 - mirror_lo, abs=1e-12)
        assert lo < k / n < hi
    assert wilson_interval(3, 10, z=0.0) == pytest.approx((0.3, 0.3))  # no confidence: the point estimate
    assert wilson_interval(30, 30)[0] == pytest.approx(30 / (30 + Z * Z), rel=1e-12)


def test_paired_difference_interval_by_hand():
    # d = +1 x 3, 0 x 6, -1 x 1: mean 0.2, sample variance (3 * 0.64 + 6 * 0.04 + 1.44) / 9
    a = [True, True, True, True, False, True, False, True, False, False]
    b = [False, False, False, True, False, True, False, True, True, False]
    half = Z * math.sqrt((3 * 0.64 + 6 * 0.04 + 1.44) / 9) / math.sqrt(10)
    diff = paired_difference(a, b)
    assert diff["pairs"] == 10 and diff["mean"] == pytest.approx(0.2)
    assert diff["ci95"] == pytest.approx([0.2 - half, 0.2 + half], rel=1e-12)


def test_paired_difference_of_nothing_and_of_one_pair():
    assert paired_difference([], []) == {"mean": 0.0, "ci95": [0.0, 0.0], "pairs": 0}
    one = paired_difference([True], [False])
    assert one["mean"] == 1.0 and one["pairs"] == 1
    assert one["ci95"] == [-1.0, 1.0]  # one pair has no spread to estimate: the whole range, never an infinity
