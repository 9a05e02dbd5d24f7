"""The one normalization of a policy's inputs: fitting, clamping, and the same numbers in torch and numpy."""

import numpy as np
import pytest
import torch

from fasa.policies.normalization import MIN_STD, Normalizer


def test_fit_clamps_dims_that_do_not_vary():
    data = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    data[:, 1] = 4.0  # a goal that never moves
    normalizer = Normalizer.fit(data)
    np.testing.assert_array_equal(normalizer.mean.numpy(), data.mean(0))
    np.testing.assert_array_equal(normalizer.std.numpy(), np.maximum(data.std(0), np.float32(MIN_STD)))
    assert normalizer.std[1].item() == np.float32(MIN_STD)
    assert normalizer.mean.dtype == torch.float32 and normalizer.dims == 3
    with pytest.raises(ValueError, match="data.shape"):
        Normalizer.fit(data[0])
    with pytest.raises(ValueError, match="one shape"):
        Normalizer(np.zeros(3), np.ones(2))


def test_tensors_and_arrays_normalize_to_the_same_bits():
    rng = np.random.default_rng(1)
    normalizer = Normalizer(rng.normal(size=5), rng.uniform(0.1, 3, size=5))
    x = rng.normal(size=(7, 5)).astype(np.float32)
    from_tensor = normalizer(torch.from_numpy(x)).numpy()
    from_array = normalizer.normalize_array(x)
    assert from_array.dtype == np.float32
    np.testing.assert_array_equal(from_tensor, from_array)
    index = np.array([4, 1])
    np.testing.assert_array_equal(normalizer.normalize_array(x[:, index], index), from_array[:, index])
    np.testing.assert_array_equal(
        normalizer(torch.from_numpy(x[:, index]), torch.from_numpy(index)).numpy(), from_array[:, index]
    )


def test_the_buffers_are_saved_with_the_module():
    normalizer = Normalizer(np.arange(3.0), np.full(3, 2.0))
    assert set(normalizer.state_dict()) == {"mean", "std"}
    other = Normalizer.identity(3)
    other.load_state_dict(normalizer.state_dict())
    np.testing.assert_array_equal(other.std.numpy(), [2.0, 2.0, 2.0])


def test_fit_range_maps_each_dims_min_and_max_onto_minus_one_and_one():
    data = np.array([[0.0, -2.0, 5.0], [1.0, 2.0, 5.0], [0.5, 0.0, 5.0]], np.float32)
    norm = Normalizer.fit_range(data)
    out = norm.normalize_array(data)
    np.testing.assert_allclose(out[:, :2].min(0), [-1, -1]) and np.testing.assert_allclose(out[:, :2].max(0), [1, 1])
    assert (out[:, 2] == 0).all()  # a constant dim: its half-range is clamped, its value maps to 0
    torch.testing.assert_close(norm.denormalize(norm(torch.from_numpy(data))), torch.from_numpy(data))
    assert torch.equal(Normalizer.fit_by(data, "zscore").std, Normalizer.fit(data).std)
    with pytest.raises(ValueError, match="'zscore' or 'minmax', got 'l2'"):
        Normalizer.fit_by(data, "l2")
