import pytest

from fasa import FASAConfig


def test_defaults_follow_the_paper():
    cfg = FASAConfig(base_steps=100)
    assert (cfg.min_steps, cfg.max_steps) == (10, 100)
    assert (cfg.s_min0, cfg.s_max0) == (50.0, 100.0)
    assert (cfg.beta, cfg.w_vision, cfg.w_force, cfg.ema) == (1.5, 0.5, 0.5, 0.5)
    assert cfg.mode == "full" and cfg.on_invalid == "fallback"
    assert cfg.contact_threshold is None and (cfg.motion_center, cfg.motion_scale) == (0.0, 1.0)


def test_small_base_steps_keep_min_at_one():
    cfg = FASAConfig(base_steps=3)
    assert cfg.min_steps == 1 and cfg.max_steps == 3 and cfg.s_max0 == 3.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"base_steps": 0}, "base_steps"),
        ({"base_steps": 10, "mode": "fast"}, "mode"),
        ({"base_steps": 10, "min_steps": 11}, "min_steps"),
        ({"base_steps": 10, "ema": 1.0}, "ema"),
        ({"base_steps": 10, "ema": -0.1}, "ema"),
        ({"base_steps": 10, "motion_scale": 0.0}, "motion_scale"),
        ({"base_steps": 10, "s_min0": 6, "s_max0": 5}, "s_max0"),
        ({"base_steps": 10, "w_force": -1}, "weights"),
        ({"base_steps": 10, "on_invalid": "ignore"}, "on_invalid"),
        ({"base_steps": 10, "contact_threshold": -1.0}, "contact_threshold"),
        ({"base_steps": 10, "beta": float("nan")}, "beta"),
    ],
)
def test_invalid_configs_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FASAConfig(**kwargs)


def test_round_trips_through_a_dict():
    cfg = FASAConfig(base_steps=16, mode="step_only", contact_threshold=0.5)
    assert FASAConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        FASAConfig.from_dict({"base_steps": 16, "speed": 2})


def test_frozen():
    with pytest.raises(AttributeError):
        FASAConfig(base_steps=10).beta = 2.0


@pytest.mark.parametrize("n", [1, 16, 250])
def test_a_static_schedule_keeps_k_and_may_run_above_it(n):
    cfg = FASAConfig(base_steps=16, mode="baseline", min_steps=1, max_steps=n)
    assert (cfg.base_steps, cfg.min_steps, cfg.max_steps) == (16, 1, n)
    assert cfg.clip(cfg.s_max0) <= n and FASAConfig.from_dict(cfg.to_dict()) == cfg
