"""The registry of evaluation modes: every name parses in one place and builds the right config."""

import pytest

from fasa.errors import UsageError
from fasa.modes import REGISTRY, check_modes, help_text, is_adaptive, mode_config, parse_mode

STATS = {"motion_median": 2.0, "motion_std": 0.5}


@pytest.mark.parametrize("name", list(REGISTRY))
def test_every_registered_mode_keeps_the_policys_k(name):
    config = mode_config(name, 16, STATS)
    assert config.base_steps == 16
    assert config.max_steps == 16  # no registered mode is slower per request than the baseline


def test_modes_build_the_papers_settings():
    assert mode_config("baseline", 100, None).mode == "baseline"
    assert mode_config("fasa", 100, None) == mode_config("fasa", 100, STATS)  # fasa ignores the statistics
    assert mode_config("fasa-force-free", 100, None).w_force == 0.0
    assert mode_config("range-only", 100, None).mode == "range_only"
    assert mode_config("step-only", 100, None).mode == "step_only"
    plus = mode_config("fasa-plus", 100, STATS)
    assert (plus.contact_threshold, plus.motion_center, plus.motion_scale) == (0.5, 2.0, 0.5)
    assert mode_config("fasa-plus", 100, {"motion_median": 0.0, "motion_std": 0.0}).motion_scale == 1e-3
    with pytest.raises(UsageError, match="fasa_stats"):
        mode_config("fasa-plus", 100, None)


def test_static_schedules_run_n_steps_under_the_policys_k():
    config = mode_config("static-7", 16, None)
    assert (config.base_steps, config.mode, config.min_steps, config.max_steps) == (16, "baseline", 1, 7)
    matched = mode_config("static-match:fasa-plus", 100, None, matched_steps=23)
    assert (matched.base_steps, matched.max_steps) == (100, 23)
    with pytest.raises(ValueError, match="measured mean steps"):
        mode_config("static-match", 100, None)


def test_names_parse_in_one_place():
    assert parse_mode("fasa").kind == "fixed"
    assert parse_mode("static-12").steps == 12
    assert parse_mode("static-match").target == "fasa"
    assert parse_mode("static-match:fasa-force-free").target == "fasa-force-free"
    assert is_adaptive("fasa") and not is_adaptive("baseline") and not is_adaptive("static-4")


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("turbo", "unknown mode 'turbo'"),
        ("static-0", "N >= 1"),
        ("static-x", "N >= 1"),
        ("static-match:baseline", "MODE must be one of"),
        ("static-match:turbo", "MODE must be one of"),
    ],
)
def test_bad_names_are_usage_errors(name, message):
    with pytest.raises(UsageError, match=message):
        parse_mode(name)


def test_check_modes_needs_targets_and_no_repeats():
    check_modes(("baseline", "fasa-plus", "static-match:fasa-plus"))
    with pytest.raises(UsageError, match="needs fasa-plus"):
        check_modes(("baseline", "static-match:fasa-plus"))
    with pytest.raises(UsageError, match="twice"):
        check_modes(("fasa", "fasa"))
    with pytest.raises(UsageError, match="at least one"):
        check_modes(())


def test_help_lists_every_entry():
    text = help_text()
    assert all(name in text for name in REGISTRY) and "static-N" in text and "static-match" in text


def test_a_static_schedule_decides_n_steps_on_every_request():
    import numpy as np

    from fasa import FASAController, Feedback

    controller = FASAController(mode_config("static-7", 16, None))
    rng = np.random.default_rng(0)
    steps = {controller.step(Feedback(qpos=rng.normal(size=9), qvel=rng.normal(size=9))).steps for _ in range(5)}
    assert steps == {7}
    bad = controller.step(Feedback(qpos=np.full(9, np.nan), qvel=np.zeros(9)))
    assert bad.fallback and bad.steps == 7  # a fallback runs the schedule's ceiling, N


def test_an_adaptive_name_carries_its_options():
    config = mode_config("fasa-plus[min=3,s0=4]", 16, STATS)
    assert (config.min_steps, config.s_min0, config.s_max0) == (3, 4.0, 8.0)  # s1 follows s0 unless given
    assert config.contact_threshold == 0.5  # the family's own settings stay
    config = mode_config("fasa[min=2,s0=3,s1=5,max=12,beta=1.2]", 16, None)
    assert (config.min_steps, config.max_steps, config.s_min0, config.s_max0, config.beta) == (2, 12, 3.0, 5.0, 1.2)
    assert is_adaptive("fasa[min=2]") and parse_mode("fasa[min=2]").family == "fasa"
    assert parse_mode("static-match:fasa-plus[min=3]").target == "fasa-plus[min=3]"
    check_modes(("fasa-plus[min=3]", "static-match:fasa-plus[min=3]"))


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("fasa[min=3", "FAMILY"),
        ("turbo[min=3]", "FAMILY"),
        ("baseline[min=3]", "only adaptive modes"),
        ("fasa[floor=3]", "bad option 'floor=3'"),
        ("fasa[min]", "bad option 'min'"),
        ("fasa[min=x]", "min needs an integer"),
        ("fasa[s0=a]", "s0 needs a number"),
        ("fasa[min=3,min=4]", "sets min twice"),
    ],
)
def test_bad_options_are_usage_errors(name, message):
    with pytest.raises(UsageError, match=message):
        parse_mode(name)


def test_options_the_config_refuses_name_the_mode():
    with pytest.raises(UsageError, match=r"fasa\[min=20\].*min_steps must be <= max_steps"):
        mode_config("fasa[min=20]", 16, None)


def test_probe_names_carry_a_tau_and_a_range():
    config = mode_config("probe[min=4,tau=0.003]", 16, None)
    assert (config.mode, config.min_steps, config.max_steps, config.probe_tau) == ("baseline", 4, 16, 0.003)
    assert is_adaptive("probe[min=4,tau=0.003]")
    stats = {"motion_median": 0.2, "motion_std": 0.1}
    combined = mode_config("fasa-plus-probe[tau=0.004]", 16, stats)
    plain = mode_config("fasa-plus", 16, stats)
    assert combined.probe_tau == 0.004 and plain.probe_tau is None
    assert {**combined.to_dict(), "probe_tau": None} == plain.to_dict()  # fasa-plus's range, the probe's choice


def test_a_probe_tau_that_is_not_positive_is_a_usage_error():
    with pytest.raises(UsageError, match="probe_tau must be > 0"):
        mode_config("probe[tau=0]", 16, None)
