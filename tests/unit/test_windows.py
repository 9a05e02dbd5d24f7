import numpy as np
import pytest

from fasa.data.windows import WindowBatches


def windows(obs, act, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    batches = WindowBatches([obs], [act], obs_horizon=2, pred_horizon=16, act_horizon=8, delta_action_dims=2, **kwargs)
    return batches.obs.numpy(), batches.actions.numpy()


def test_windows_pad_like_diffusion_policy():
    length = 20
    obs = np.arange(length + 1, dtype=np.float32)[:, None].repeat(2, 1)
    act = np.stack([np.arange(length), np.arange(length), np.full(length, -1.0)], 1).astype(np.float32)
    o, a = windows(obs, act)
    assert o.shape[1:] == (2, 2) and a.shape[1:] == (16, 3)
    assert len(o) == length - 16 + 8 + 1  # starts from -1 to length - pred + act - 1
    # the first window repeats the first frame and action
    assert o[0, :, 0].tolist() == [0, 0] and a[0, :2, 0].tolist() == [0, 0]
    # the last window runs 7 steps past the end, padded with a 'stay' action
    last = a[-1]
    assert last[:9, 0].tolist() == list(range(11, 20)) and np.all(last[9:, :2] == 0) and np.all(last[9:, 2] == -1)
    # a window's last observed frame lines up with its action at index obs_horizon - 1
    assert np.all(o[:, -1, 0] == np.maximum(a[:, 1, 0], 0))


def test_an_episode_whose_lengths_do_not_line_up_is_refused_naming_it():
    obs, act = np.zeros((21, 2), np.float32), np.zeros((20, 3), np.float32)
    with pytest.raises(ValueError, match="episode 0 needs one more observation than actions, got 20 and 20"):
        windows(obs[:20], act)
    with pytest.raises(ValueError, match="episode 0 has 19 camera frames for 21 states"):
        windows(obs, act, frames=[np.zeros((19, 4, 4, 3), np.uint8)])
