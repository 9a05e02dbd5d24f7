"""State completion: which state dims the camera must fill, and the module that fills them."""

import numpy as np
import pytest
import torch

from fasa.policies.completion import StateCompletion, find_derived_dims, match_state_dims
from fasa.policies.normalization import Normalizer


def test_the_completed_state_puts_every_dim_in_its_place():
    # completed dims: rgb dim 1, an estimate, rgb dim 0, a derived dim, another estimate
    completion = StateCompletion((1, -1, 0, -2, -1), obs_dim=2, feature_dim=3)
    completion.target = Normalizer(np.array([0.0, 1.0, 2.0, 3.0, 4.0]), np.array([1.0, 2.0, 4.0, 1.0, 1.0]))
    state = torch.tensor([[[10.0, 20.0]]])
    features = torch.randn(1, 1, 3)
    with torch.no_grad():
        completion.derived_weight.copy_(torch.tensor([[1.0, 0.0, 0.0, 2.0]]))  # [rgb 0, rgb 1, est 1, est 4]
        completed, estimate = completion(state, features, state)
    assert completed.shape == (1, 1, 5) and estimate.shape == (1, 1, 2)
    torch.testing.assert_close(completed[0, 0, [0, 2]], torch.tensor([(20.0 - 0) / 1, (10.0 - 2) / 4]))
    torch.testing.assert_close(completed[0, 0, [1, 4]], estimate[0, 0])
    torch.testing.assert_close(completed[0, 0, 3], 10.0 + 2 * estimate[0, 0, 1])


def test_the_derived_map_is_stored_in_normalized_units():
    rng = np.random.default_rng(0)
    completion = StateCompletion((0, -1, -2), obs_dim=2, feature_dim=3)
    completion.target = Normalizer(rng.normal(size=3), rng.uniform(0.5, 2, size=3))
    inputs = Normalizer(rng.normal(size=2), rng.uniform(0.5, 2, size=2))
    weight, bias = np.array([[1.5, -2.0, 0.5]]), np.array([0.25])  # derived = A @ [rgb 0, rgb 1, est] + k (raw)
    completion.set_derived_map(weight, bias, inputs=inputs)
    raw_state, raw_estimate = rng.normal(size=(4, 2)), rng.normal(size=(4, 1))
    mean, std = completion.target.mean.double().numpy(), completion.target.std.double().numpy()
    normalized_inputs = np.concatenate(
        [(raw_state - inputs.mean.double().numpy()) / inputs.std.double().numpy(), (raw_estimate - mean[1]) / std[1]],
        axis=1,
    )
    derived = (
        normalized_inputs @ completion.derived_weight.double().numpy().T + completion.derived_bias.double().numpy()
    )
    expected = (np.concatenate([raw_state, raw_estimate], axis=1) @ weight.T + bias - mean[2]) / std[2]
    np.testing.assert_allclose(derived, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="derived_map"):
        completion.set_derived_map(weight[:, :2], bias, inputs=inputs)


def test_head_targets_are_the_camera_only_dims_normalized():
    completion = StateCompletion((0, -1, -2, -1), obs_dim=1, feature_dim=2)
    completion.target = Normalizer(np.array([0.0, 1.0, 0.0, -1.0]), np.array([1.0, 2.0, 1.0, 4.0]))
    full = np.array([[5.0, 3.0, 7.0, 3.0]], dtype=np.float32)
    targets = completion.targets(full)
    assert targets.dtype == np.float32
    np.testing.assert_array_equal(targets, [[1.0, 1.0]])


def test_derived_dims_are_found_by_exact_linear_fits():
    rng = np.random.default_rng(0)
    rgb = [rng.normal(size=(30, 4)) for _ in range(3)]  # the rgb state: 4 dims
    cube = [rng.normal(size=(30, 2)) for _ in range(3)]  # what only the camera shows
    # the full state: rgb dims 2 and 0, the cube, then rgb dim 1 - cube x (a derived vector)
    full = [np.column_stack([r[:, 2], r[:, 0], c, r[:, 1] - c[:, 0]]) for r, c in zip(rgb, cube, strict=True)]
    matched = match_state_dims(rgb, full)
    assert matched == [2, 0, -1, -1, -1]
    completion, weight, bias = find_derived_dims(rgb, full, matched)
    assert completion == [2, 0, -1, -1, -2]
    # derived = A @ [rgb state, estimated dims] + k: rgb dim 1 minus the first estimated dim
    np.testing.assert_allclose(weight, [[0, 1, 0, 0, -1, 0]], atol=1e-9)
    np.testing.assert_allclose(bias, [0], atol=1e-9)
    # too few frames fit any column exactly: the fit must also hold on the episodes it did not see
    few_rgb = [rng.normal(size=(2, 4)) for _ in range(2)]
    few_full = [np.column_stack([r[:, 0], rng.normal(size=2)]) for r in few_rgb]
    assert find_derived_dims(few_rgb, few_full, [0, -1])[0] == [0, -1]
    assert find_derived_dims(rgb[:1], full[:1], matched)[0] == matched  # one episode derives nothing
