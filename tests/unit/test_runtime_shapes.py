"""FASARuntime checks each episode's feedback shapes (fasa.feedback_shapes): Feedback alone flattens them."""

import numpy as np
import pytest

from fasa import Encoding, FASARuntime


class ShapedPolicy:
    """A policy whose encoder reports the qpos, qvel and vision its observation holds, as given."""

    base_steps = 10

    def encode(self, observation):
        qpos, qvel, vision = observation
        return Encoding(condition=None, qpos=qpos, qvel=qvel, vision=vision)

    def generate(self, encoding, num_steps, generator=None):
        return np.zeros((4, 2))


def joints(n=7, batch=None):
    return np.zeros(n) if batch is None else np.zeros((batch, n))


GOOD = (joints(), joints(), np.ones(4))


def refused(runtime, observation, force=None):
    with pytest.raises(ValueError) as error:
        runtime.act(observation, force)
    message = str(error.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize(
    ("observation", "force", "field", "shapes"),
    [
        ((joints(batch=1), joints(batch=1), None), None, "qpos", ["(joints,)", "(1, 7)"]),
        ((joints(batch=3), joints(batch=3), None), None, "qpos", ["(joints,)", "(3, 7)"]),
        ((np.float64(0.0), np.float64(0.0), None), None, "qpos", ["(joints,)", "()"]),
        ((joints(), joints(3), None), None, "qvel", ["(7,)", "(3,)"]),
        ((joints(), joints(batch=1), None), None, "qvel", ["(7,)", "(1, 7)"]),
        (GOOD, 1.0, "force", ["(3,)", "(6,)", "shape ()"]),
        (GOOD, np.zeros(2), "force", ["(3,)", "shape (2,)"]),
        (GOOD, np.zeros(4), "force", ["(3,)", "shape (4,)"]),
        (GOOD, np.zeros((1, 3)), "force", ["(3,)", "shape (1, 3)"]),
        (GOOD, np.zeros((2, 3)), "force", ["(3,)", "shape (2, 3)"]),
    ],
)
def test_a_wrong_shape_is_one_line_naming_the_field_and_both_shapes(observation, force, field, shapes):
    runtime = FASARuntime(ShapedPolicy())
    message = refused(runtime, observation, force)
    assert message.startswith(f"request 0 since reset: Feedback.{field} ")
    assert all(shape in message for shape in shapes), message
    assert runtime.controller.t == 0  # refused before the controller saw it


def test_force_is_three_numbers_per_contact():
    assert "newtons" in refused(FASARuntime(ShapedPolicy()), GOOD, np.zeros(2))


@pytest.mark.parametrize("force", [None, np.zeros(3), np.ones(6), [0.0, 0.0, 1.0], np.zeros(9, np.float32)])
def test_good_shapes_pass(force):
    runtime = FASARuntime(ShapedPolicy())
    for _ in range(3):
        runtime.act(GOOD, force)
    assert runtime.controller.t == 3
    assert runtime.feedback_shapes.fixed["qpos"] == (7,)


def test_a_vision_feature_may_have_any_shape():
    runtime = FASARuntime(ShapedPolicy())
    runtime.act((joints(), joints(), np.ones((2, 3))))
    runtime.act((joints(), joints(), np.ones((2, 3))))


@pytest.mark.parametrize(
    ("later", "force", "field", "was", "now"),
    [
        ((joints(9), joints(9), np.ones(4)), np.zeros(6), "qpos", "(7,)", "(9,)"),
        ((joints(), joints(), np.ones(5)), np.zeros(6), "vision", "(4,)", "(5,)"),
        ((joints(), joints(), np.ones((1, 4))), np.zeros(6), "vision", "(4,)", "(1, 4)"),
        (GOOD, np.zeros(3), "force", "(6,)", "(3,)"),
    ],
)
def test_a_later_request_whose_shapes_differ_from_the_first_is_refused(later, force, field, was, now):
    runtime = FASARuntime(ShapedPolicy())
    runtime.act(GOOD, np.zeros(6))
    runtime.act(GOOD, np.zeros(6))
    message = refused(runtime, later, force)
    assert message.startswith(f"request 2 since reset: Feedback.{field} has shape {now}")
    assert f"the episode's first request had {was}" in message and "reset()" in message


def test_the_first_request_after_reset_fixes_the_shapes_again():
    runtime = FASARuntime(ShapedPolicy())
    runtime.act(GOOD, np.zeros(6))
    runtime.reset()
    other = (joints(9), joints(9), np.ones(5))
    runtime.act(other, np.zeros(3))
    runtime.act(other, np.zeros(3))
    assert refused(runtime, GOOD, np.zeros(3)).startswith("request 2 since reset: Feedback.qpos has shape (7,)")


def test_a_refused_first_request_fixes_nothing():
    runtime = FASARuntime(ShapedPolicy())
    refused(runtime, (joints(batch=1), joints(batch=1), None))
    assert runtime.feedback_shapes.fixed == {}
    runtime.act(GOOD)  # the next request fixes the episode's shapes
    assert runtime.feedback_shapes.fixed["qpos"] == (7,)


def test_a_force_may_first_come_later_in_the_episode_and_is_checked_then():
    """None (no force this request) fixes nothing: a client may send the force only sometimes."""
    runtime = FASARuntime(ShapedPolicy())
    runtime.act(GOOD, None)
    assert "Feedback.force must be 1-D" in refused(runtime, GOOD, np.zeros(2))
    runtime.act(GOOD, np.zeros(6))
    runtime.act(GOOD, None)
    assert "Feedback.force has shape (3,)" in refused(runtime, GOOD, np.zeros(3))


def test_begin_checks_as_act_does():
    """fasa serve's batched path goes through begin: the same check."""
    runtime = FASARuntime(ShapedPolicy())
    with pytest.raises(ValueError, match=r"^request 0 since reset: Feedback.qpos must be 1-D"):
        runtime.begin((joints(batch=2), joints(batch=2), None))
