"""The controller against hand-worked traces of the equations and their properties."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fasa import FASAConfig, FASAController, Feedback

E1, E2 = np.array([1.0, 0.0]), np.array([0.0, 1.0])
ZERO2 = np.zeros(2)


def fb(qpos=ZERO2, qvel=ZERO2, vision=None, force=None):
    return Feedback(qpos=qpos, qvel=qvel, vision=vision, force=force)


def sigmoid(x):
    return 1 / (1 + math.exp(-x))


def test_hand_worked_trace_full_mode():
    # K = 10: min 1, max 10, s_min0 = 5, s_max0 = 10.
    ctrl = FASAController(FASAConfig(base_steps=10))
    # t = 0: alpha = 1, bounds unchanged, MotionIndex = 0 -> s_opt = 5 + 5 * 0.5 = 7.5 -> 8.
    d0 = ctrl.step(fb(vision=E1, force=E1))
    assert (d0.alpha, d0.s_min, d0.s_max, d0.motion_index, d0.s_opt, d0.steps) == (1.0, 5.0, 10.0, 0.0, 7.5, 8)
    # t = 1: nothing changed -> deltas -1, alpha = -1 + 1.5 = 0.5;
    # s_min = 0.5 * 5 + 0.5 * 0.5 * 5 = 3.75, s_max = 7.5; s_opt = 3.75 + 3.75 * 0.5 = 5.625 -> 6.
    d1 = ctrl.step(fb(vision=E1, force=E1))
    assert d1.alpha == pytest.approx(0.5)
    assert (d1.delta_vision, d1.delta_force) == (pytest.approx(-1.0), pytest.approx(-1.0))
    assert (d1.s_min, d1.s_max, d1.s_opt, d1.steps) == (
        pytest.approx(3.75),
        pytest.approx(7.5),
        pytest.approx(5.625),
        6,
    )
    # t = 2: vision reversed (delta 1), force orthogonal (delta 0): alpha = 0.5 + 1.5 = 2;
    # s_min = 0.5 * 3.75 + 3.75 = 5.625, s_max = clip(0.5 * 7.5 + 7.5) = 10;
    # |qvel| = 5, |dq| = 0 -> s_opt = 5.625 + 4.375 * sigmoid(5).
    d2 = ctrl.step(fb(qvel=np.array([3.0, 4.0]), vision=-E1, force=E2))
    assert d2.alpha == pytest.approx(2.0)
    assert d2.s_min == pytest.approx(5.625) and d2.s_max == 10.0
    assert d2.motion_index == pytest.approx(5.0)
    assert d2.s_opt == pytest.approx(5.625 + 4.375 * sigmoid(5.0))
    assert d2.steps == 10
    # t = 3: position moved by (0.6, 0.8): MotionIndex = |qvel| + |dq| = 0 + 1.
    d3 = ctrl.step(fb(qpos=np.array([0.6, 0.8]), vision=-E1, force=E2))
    assert d3.motion_index == pytest.approx(1.0)
    assert ctrl.t == 4


def test_force_free_variant_uses_vision_alone():
    ctrl = FASAController(FASAConfig(base_steps=10, w_force=0.0))
    ctrl.step(fb(vision=E1, force=E1))
    d = ctrl.step(fb(vision=E2, force=-E1))  # vision orthogonal: delta 0 -> alpha = beta
    assert d.alpha == pytest.approx(1.5)


def test_one_signal_missing_uses_the_other():
    ctrl = FASAController(FASAConfig(base_steps=10))
    ctrl.step(fb(vision=E1))
    d = ctrl.step(fb(vision=-E1))
    assert d.alpha == pytest.approx(2.5) and d.delta_force is None


def test_no_signal_gives_alpha_one():
    ctrl = FASAController(FASAConfig(base_steps=10))
    ctrl.step(fb())
    assert ctrl.step(fb()).alpha == 1.0


def test_signal_absent_at_previous_step_is_not_compared():
    ctrl = FASAController(FASAConfig(base_steps=10))
    ctrl.step(fb(vision=E1))
    d = ctrl.step(fb(vision=E1, force=E1))
    assert d.delta_force is None and d.alpha == pytest.approx(0.5)


def test_zero_force_reads_as_half_changed_without_threshold():
    ctrl = FASAController(FASAConfig(base_steps=10, w_vision=0.0))
    ctrl.step(fb(force=np.zeros(6)))
    d = ctrl.step(fb(force=np.zeros(6)))
    assert d.delta_force == 0.0 and d.alpha == pytest.approx(1.5)


@pytest.mark.parametrize(
    ("before", "now", "delta"),
    [
        (np.zeros(3), np.array([0.1, 0, 0]), -1.0),  # both below 0.5 N: no change
        (np.zeros(3), np.array([2.0, 0, 0]), 1.0),  # contact made
        (np.array([2.0, 0, 0]), np.array([0.1, 0, 0]), 1.0),  # contact broken
        (np.array([2.0, 0, 0]), np.array([0, 3.0, 0]), 0.0),  # two contacts: plain cosine
    ],
)
def test_contact_aware_force_cosine(before, now, delta):
    ctrl = FASAController(FASAConfig(base_steps=10, w_vision=0.0, contact_threshold=0.5))
    ctrl.step(fb(force=before))
    assert ctrl.step(fb(force=now)).delta_force == pytest.approx(delta)


def test_motion_center_and_scale():
    cfg = FASAConfig(base_steps=10, mode="step_only", motion_center=2.0, motion_scale=0.5)
    d = FASAController(cfg).step(fb(qvel=np.array([3.0, 0.0])))
    assert d.s_opt == pytest.approx(5 + 5 * sigmoid((3.0 - 2.0) / 0.5))


def test_range_only_samples_at_upper_bound():
    ctrl = FASAController(FASAConfig(base_steps=10, mode="range_only"))
    ctrl.step(fb(vision=E1, force=E1))
    d = ctrl.step(fb(vision=E1, force=E1))
    assert d.s_max == pytest.approx(7.5) and d.steps == 8


@pytest.mark.parametrize(("mode", "steps"), [("step_only", 9), ("baseline", 12)])
def test_step_only_and_baseline_keep_bounds(mode, steps):
    # K = 12: bounds stay [6, 12] however the signals change; MotionIndex 0 -> s_opt = 9.
    ctrl = FASAController(FASAConfig(base_steps=12, mode=mode))
    for vision in (E1, E1, -E1, E2):
        d = ctrl.step(fb(vision=vision, force=E1))
        assert (d.s_min, d.s_max, d.steps) == (6.0, 12.0, steps)


@pytest.mark.parametrize("n", [1, 4, 12, 16])
def test_baseline_runs_max_steps_a_static_schedule(n):
    # static-N keeps the policy's K and runs N = max_steps, also above K.
    cfg = FASAConfig(base_steps=12, mode="baseline", min_steps=1, max_steps=n)
    ctrl = FASAController(cfg)
    decisions = [ctrl.step(fb(vision=v, force=E1, qvel=np.array([q, 0.0]))) for v, q in ((E1, 0), (-E1, 5), (E2, 50))]
    assert [d.steps for d in decisions] == [n, n, n]
    assert ctrl.step(fb(vision=np.array([np.nan, 0.0]))).steps == n  # and so does a fallback


def test_reset_restores_initial_state():
    ctrl = FASAController(FASAConfig(base_steps=10))
    ctrl.step(fb(vision=E1))
    ctrl.step(fb(vision=E1))
    ctrl.reset()
    d = ctrl.step(fb(vision=-E1))
    assert d.alpha == 1.0 and (d.s_min, d.s_max) == (5.0, 10.0) and ctrl.t == 1


def test_fallback_leaves_state_untouched():
    cfg = FASAConfig(base_steps=10)
    clean, noisy = FASAController(cfg), FASAController(cfg)
    trace = [fb(vision=E1, force=E1), fb(vision=E2, force=E1), fb(vision=-E1, force=E2, qvel=np.array([1.0, 0]))]
    expected = [clean.step(x) for x in trace]
    got = [noisy.step(trace[0]), noisy.step(trace[1])]
    bad = noisy.step(fb(vision=np.array([np.nan, 0.0]), force=E1))
    assert bad.fallback and bad.steps == cfg.max_steps and math.isnan(bad.alpha)
    got.append(noisy.step(trace[2]))
    assert got == expected and noisy.t == 3


def test_raise_names_the_field():
    ctrl = FASAController(FASAConfig(base_steps=10, on_invalid="raise"))
    with pytest.raises(ValueError, match="force"):
        ctrl.step(fb(force=np.array([np.inf, 0.0])))


def test_dimension_change_is_always_an_error():
    ctrl = FASAController(FASAConfig(base_steps=10))
    ctrl.step(fb(vision=np.ones(3)))
    with pytest.raises(ValueError, match="vision"):
        ctrl.step(fb(vision=np.ones(4)))
    ctrl.reset()
    ctrl.step(fb(vision=np.ones(4)))  # a new episode may change it


def test_rejects_non_config():
    with pytest.raises(TypeError):
        FASAController({"base_steps": 10})


# -- finite but extreme feedback: no NaN, no exception, no lost state ----------------------------------------------


def assert_sane(cfg, ctrl, d):
    assert type(d.steps) is int and cfg.min_steps <= d.steps <= cfg.max_steps
    for bound in (d.s_min, d.s_max, ctrl.s_min, ctrl.s_max):
        assert math.isfinite(bound) and cfg.min_steps <= bound <= cfg.max_steps
    assert d.s_min <= d.s_max


@pytest.mark.parametrize("field", ["vision", "force"])
@pytest.mark.parametrize("threshold", [None, 0.5])
def test_huge_vision_or_force_is_ordinary_feedback(field, threshold):
    # Regression: 1e200 entries overflowed the cosine's dot products, NaN went into s_min/s_max, and every
    # later call raised "cannot convert float NaN to integer" until reset().
    cfg = FASAConfig(base_steps=10, contact_threshold=threshold)
    huge, unit = FASAController(cfg), FASAController(cfg)
    for signal in (E1, E1, -E1, E2, E1):
        d = huge.step(fb(**{field: 1e200 * signal}))
        expected = unit.step(fb(**{field: signal}))
        assert not d.fallback and math.isfinite(d.alpha)
        assert_sane(cfg, huge, d)
        assert (d.steps, d.alpha, d.s_min, d.s_max) == (
            expected.steps,
            pytest.approx(expected.alpha),
            pytest.approx(expected.s_min),
            pytest.approx(expected.s_max),
        )


def test_huge_velocity_is_ordinary_feedback():
    # Regression: qvel near 1e308 gave MotionIndex = inf with fallback=False.
    cfg = FASAConfig(base_steps=10)
    d = FASAController(cfg).step(fb(qvel=np.array([1e308, 1e308])))
    assert not d.fallback and d.motion_index == pytest.approx(math.sqrt(2) * 1e308)
    assert d.s_opt == d.s_max and d.steps == 10  # sigmoid(huge) = 1


@pytest.mark.parametrize(
    "bad",
    [
        fb(qvel=np.array([1.5e308, 1.5e308])),  # |qvel| itself beyond the float range
        fb(qpos=np.array([1.7e308, 0.0]), qvel=np.array([1e308, 0.0])),  # |q - q_prev| + |qvel| beyond it
    ],
)
def test_motion_index_beyond_floats_is_invalid_feedback(bad):
    cfg = FASAConfig(base_steps=10)
    clean, noisy = FASAController(cfg), FASAController(cfg)
    trace = [fb(vision=E1, force=E1), fb(vision=E2, force=E1), fb(vision=-E1, force=E2, qvel=np.array([1.0, 0]))]
    expected = [clean.step(x) for x in trace]
    got = [noisy.step(trace[0])]
    d = noisy.step(bad)
    assert d.fallback and d.steps == cfg.max_steps and math.isnan(d.alpha) and math.isnan(d.motion_index)
    assert (d.s_min, d.s_max) == (expected[0].s_min, expected[0].s_max)
    got += [noisy.step(x) for x in trace[1:]]
    assert got == expected and noisy.t == 3


def test_raise_names_what_became_non_finite():
    ctrl = FASAController(FASAConfig(base_steps=10, on_invalid="raise"))
    with pytest.raises(ValueError, match="MotionIndex became non-finite"):
        ctrl.step(fb(qvel=np.array([1.5e308, 1.5e308])))
    assert ctrl.t == 0 and ctrl.step(fb()).alpha == 1.0  # the raising call changed nothing


finite = st.floats(allow_nan=False, allow_infinity=False)  # unbounded, subnormals included
vectors = st.lists(finite, min_size=3, max_size=3).map(np.array)
feedbacks = st.builds(
    lambda q, v, vis, f: Feedback(qpos=q, qvel=v, vision=vis, force=f),
    vectors,
    vectors,
    st.one_of(st.none(), vectors),
    st.one_of(st.none(), vectors),
)


@st.composite
def configs(draw):
    base_steps = draw(st.integers(1, 200))
    max_steps = draw(st.one_of(st.none(), st.integers(1, 400)))  # a static schedule may run above K
    min_steps = draw(st.integers(1, max_steps) if max_steps else st.one_of(st.none(), st.integers(1, base_steps)))
    return FASAConfig(
        base_steps=base_steps,
        mode=draw(st.sampled_from(["full", "range_only", "step_only", "baseline"])),
        min_steps=min_steps,
        max_steps=max_steps,
        ema=draw(st.floats(0, 0.99)),
        contact_threshold=draw(st.one_of(st.none(), st.floats(min_value=0, allow_infinity=False))),
    )


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(configs(), st.lists(feedbacks, min_size=1, max_size=12))
def test_bounds_and_steps_stay_in_range(cfg, trace):
    ctrl = FASAController(cfg)
    for item in trace:
        first = ctrl.t == 0
        d = ctrl.step(item)  # never raises on finite feedback of consistent dimensions
        assert_sane(cfg, ctrl, d)
        if cfg.mode == "baseline" or d.fallback:
            assert d.steps == cfg.max_steps
        if first and not d.fallback:
            assert d.alpha == 1.0
        if not d.fallback:
            assert all(math.isfinite(x) for x in (d.alpha, d.motion_index, d.s_opt))
            assert all(x is None or -1.0 <= x <= 1.0 for x in (d.delta_vision, d.delta_force))
        if cfg.mode in ("step_only", "baseline"):
            assert (d.s_min, d.s_max) == (cfg.clip(cfg.s_min0), cfg.clip(cfg.s_max0))


bad_feedbacks = st.sampled_from(
    [
        fb(qpos=np.zeros(3), qvel=np.array([np.nan, 0.0, 0.0])),  # non-finite feedback
        fb(qpos=np.zeros(3), qvel=np.full(3, 1.5e308)),  # finite feedback, non-finite MotionIndex
    ]
)


@pytest.mark.slow
@settings(max_examples=200, deadline=None)
@given(configs(), st.lists(feedbacks, min_size=1, max_size=10), st.data())
def test_a_fallback_leaves_the_state_untouched(cfg, trace, data):
    where = data.draw(st.integers(0, len(trace)))
    clean, noisy = FASAController(cfg), FASAController(cfg)
    expected = [clean.step(x) for x in trace]
    got = [noisy.step(x) for x in trace[:where]]
    bad = noisy.step(data.draw(bad_feedbacks))
    assert bad.fallback and bad.steps == cfg.max_steps and math.isnan(bad.alpha)
    got += [noisy.step(x) for x in trace[where:]]
    assert got == expected
    assert (noisy.t, noisy.s_min, noisy.s_max) == (clean.t, clean.s_min, clean.s_max)


@settings(max_examples=200, deadline=None)
@given(st.integers(2, 200), st.floats(min_value=0, allow_infinity=False), st.floats(min_value=0, allow_infinity=False))
def test_steps_monotone_in_motion_index(base_steps, a, b):
    cfg = FASAConfig(base_steps=base_steps, mode="step_only")
    low, high = sorted((a, b))
    slow = FASAController(cfg).step(fb(qvel=np.array([low, 0.0])))
    fast = FASAController(cfg).step(fb(qvel=np.array([high, 0.0])))
    assert slow.steps <= fast.steps and slow.s_opt <= fast.s_opt
