import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fasa import Feedback, ProprioNormalizer
from fasa.feedback import contact_cosine, cosine, motion_index


def test_cosine_of_zero_vector_is_zero():
    assert cosine(np.zeros(3), np.array([1.0, 2, 3])) == 0.0
    assert cosine(np.array([1.0, 0]), np.array([2.0, 0])) == pytest.approx(1.0)


def test_contact_cosine_without_threshold_is_plain():
    a, b = np.array([1.0, 0]), np.array([0.0, 1])
    assert contact_cosine(a, b, None) == cosine(a, b)


def test_motion_index_first_step_has_no_position_term():
    assert motion_index(np.ones(2), np.array([3.0, 4.0]), None) == 5.0
    assert motion_index(np.ones(2), np.zeros(2), np.zeros(2)) == pytest.approx(np.sqrt(2))


def test_feedback_flattens_and_requires_proprio():
    f = Feedback(qpos=[[1, 2]], qvel=[3, 4], vision=np.ones((2, 2)))
    assert f.qpos.shape == (2,) and f.vision.shape == (4,) and f.force is None
    with pytest.raises(ValueError, match="qpos"):
        Feedback(qpos=None, qvel=[1])
    assert Feedback(qpos=[1], qvel=[np.nan]).first_non_finite() == "qvel"


def test_proprio_normalizer_fit_round_trip():
    rng = np.random.default_rng(0)
    qpos, qvel = rng.normal(2, 3, (500, 9)), rng.normal(0, 0.5, (500, 9))
    qvel[:, 8] = 0.0  # a joint that never moves is scaled by min_std, not by 0
    norm = ProprioNormalizer.fit(qpos, qvel)
    p, v = norm.normalize(qpos[0], qvel[0])
    assert np.all(np.isfinite(v))
    assert np.allclose(p, (qpos[0] - qpos.mean(0)) / qpos.std(0))
    assert ProprioNormalizer.from_dict(norm.to_dict()).normalize(qpos[0], qvel[0])[0] == pytest.approx(p)
    with pytest.raises(ValueError, match="joint"):
        norm.normalize(np.zeros(7), np.zeros(9))


# -- overflow and underflow: any finite input gives a finite answer ----------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)  # unbounded, subnormals included


def vectors(size):
    return st.lists(finite, min_size=size, max_size=size).map(np.array)


pairs = st.integers(1, 6).flatmap(lambda n: st.tuples(vectors(n), vectors(n)))


def plain_cosine(a, b):
    """The formula as written, for inputs whose squares stay in float range."""
    return float(np.dot(a, b)) / (max(np.sqrt(np.dot(a, a)), 1e-8) * max(np.sqrt(np.dot(b, b)), 1e-8))


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(pairs)
def test_cosine_is_finite_and_bounded_for_any_finite_input(pair):
    a, b = pair
    c = cosine(a, b)
    assert math.isfinite(c) and -1.0 <= c <= 1.0
    assert cosine(b, a) == c


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 6).flatmap(lambda n: st.tuples(*[st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n)] * 2)))
def test_cosine_of_ordinary_input_is_the_plain_formula(pair):
    a, b = np.array(pair[0]), np.array(pair[1])
    assert cosine(a, b) == pytest.approx(min(1.0, max(-1.0, plain_cosine(a, b))), rel=1e-12, abs=1e-300)


@settings(max_examples=200, deadline=None)
@given(vectors(4), st.integers(-400, 400))
def test_cosine_ignores_the_scale_of_vectors_above_eps(a, k):
    with np.errstate(over="ignore"):
        scaled = np.ldexp(a, k)
    assume(np.isfinite(scaled).all() and min(math.hypot(*a), math.hypot(*scaled)) >= 1e-7)
    assert cosine(scaled, a) == pytest.approx(1.0, rel=1e-12)
    assert cosine(scaled, -a) == pytest.approx(-1.0, rel=1e-12)


@pytest.mark.parametrize("big", [1e200, 1e308])
def test_cosine_of_huge_vectors(big):
    # The old dot products overflowed to inf, and inf / inf made the cosine NaN.
    a, b = np.array([big, 0.0, big]), np.array([0.0, big, big])
    assert cosine(a, a) == pytest.approx(1.0) and cosine(a, -a) == pytest.approx(-1.0)
    assert cosine(a, b) == pytest.approx(0.5)
    assert cosine(a, np.array([1.0, 0.0, 1.0])) == pytest.approx(1.0)


def test_cosine_of_subnormal_vectors_keeps_the_eps_convention():
    tiny = np.array([5e-324, 0.0])
    assert cosine(tiny, np.array([1.0, 0.0])) == pytest.approx(0.0, abs=1e-300)
    assert cosine(tiny, tiny) == 0.0  # |tiny|^2 / eps^2: far below the float range
    # Just below eps the norm is floored at eps, whatever scale the vectors have.
    small = np.array([1e-9, 0.0])
    assert cosine(small, np.array([1e300, 0.0])) == pytest.approx(0.1)
    assert cosine(small, small) == pytest.approx(0.01)


def test_contact_cosine_compares_huge_and_tiny_norms_exactly():
    huge = np.full(3, 1e200)
    assert contact_cosine(huge, huge, 0.5) == pytest.approx(1.0)  # two contacts: plain cosine, not NaN
    assert contact_cosine(huge, np.zeros(3), 0.5) == -1.0  # contact made
    # |(1e-170, 0)| = 1e-170 is above a 1e-200 N threshold, although its square underflows to 0.
    assert contact_cosine(np.array([1e-170, 0.0]), np.zeros(2), 1e-200) == -1.0
    assert contact_cosine(np.zeros(2), np.zeros(2), 0.0) == 0.0  # |0| >= 0: two 'contacts', cosine 0


@settings(max_examples=300, deadline=None)
@given(pairs, st.floats(min_value=0, allow_infinity=False))
def test_contact_cosine_thresholds_the_true_norm(pair, threshold):
    force, previous = pair
    c = contact_cosine(force, previous, threshold)
    assert math.isfinite(c) and -1.0 <= c <= 1.0
    norms = math.hypot(*force), math.hypot(*previous)
    assume(all(abs(n - threshold) > 1e-12 * threshold for n in norms))  # no tie within rounding
    now, before = (n >= threshold for n in norms)
    if now != before:
        assert c == -1.0
    elif not now:
        assert c == 1.0


def exact_distance(a, b):
    """|a - b| from exact rationals, as the float difference itself may overflow."""
    try:
        return math.hypot(*(float(Fraction(x) - Fraction(y)) for x, y in zip(a, b, strict=True)))
    except OverflowError:
        return math.inf


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(st.integers(1, 6).flatmap(lambda n: st.tuples(vectors(n), vectors(n), vectors(n))))
def test_motion_index_is_the_true_norm_sum(triple):
    qpos, qvel, previous = triple
    assert motion_index(qpos, qvel, None) == pytest.approx(math.hypot(*qvel), rel=1e-12)
    index, expected = motion_index(qpos, qvel, previous), math.hypot(*qvel) + exact_distance(qpos, previous)
    if max(index, expected) < 1.7e308:
        assert index == pytest.approx(expected, rel=1e-12)
    else:  # at the float limit rounding decides between the largest float and inf: both are there
        assert min(index, expected) >= 1.7e308 * (1 - 1e-9)


def test_motion_index_of_huge_velocity_and_position_jump():
    # The old sum of squares overflowed: a qvel near 1e308 gave MotionIndex = inf.
    assert motion_index(np.zeros(2), np.array([1e308, 1e308]), None) == pytest.approx(math.sqrt(2) * 1e308)
    # q - q_prev = 1.5e308 is finite although q and q_prev are both near the float limit.
    step = motion_index(np.array([1e308]), np.zeros(1), np.array([-5e307]))
    assert step == pytest.approx(1.5e308)
    # Beyond the float range it is inf (which the controller treats as invalid feedback).
    assert motion_index(np.array([1.5e308]), np.zeros(1), np.array([-1.5e308])) == math.inf
