import numpy as np
import pytest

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
