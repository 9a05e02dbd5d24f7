import numpy as np
import pytest

from fasa import ActionResult, Encoding, FASAConfig, FASARuntime


class RecordingPolicy:
    """A policy whose encoder reports a fixed scene: FASA should then shrink the range."""

    base_steps = 20

    def __init__(self):
        self.encodes, self.generated = 0, []

    def encode(self, observation):
        self.encodes += 1
        return Encoding(condition=observation, qpos=np.zeros(3), qvel=np.zeros(3), vision=np.ones(4))

    def generate(self, encoding, num_steps, generator=None):
        self.generated.append(num_steps)
        return np.full((8, 2), float(num_steps))


def test_runtime_wires_encoder_controller_and_sampler():
    policy = RecordingPolicy()
    runtime = FASARuntime(policy)
    assert runtime.config == FASAConfig(base_steps=20)
    results = [runtime.act(observation=np.zeros(5), force=np.ones(6)) for _ in range(4)]
    assert policy.encodes == 4  # one encoder call per request, no extra one for FASA
    assert policy.generated == [r.decision.steps for r in results]
    assert all(isinstance(r, ActionResult) and r.actions.shape == (8, 2) for r in results)
    # Unchanged scene and force: alpha = 0.5 shrinks the bounds, so steps fall.
    assert policy.generated[0] == 15 and policy.generated[-1] < policy.generated[1] < policy.generated[0]
    assert set(results[0].timing_ms) == {"encode", "controller", "denoise", "retry", "total"}
    assert results[0].timing_ms["total"] >= results[0].timing_ms["denoise"] >= 0
    assert all(not r.retried and r.steps == r.decision.steps for r in results)


def test_reset_starts_a_new_episode():
    runtime = FASARuntime(RecordingPolicy())
    runtime.act(np.zeros(5))
    runtime.act(np.zeros(5))
    runtime.reset()
    assert runtime.act(np.zeros(5)).decision.alpha == 1.0


def test_baseline_mode_runs_k_steps():
    policy = RecordingPolicy()
    runtime = FASARuntime(policy, FASAConfig(base_steps=20, mode="baseline"))
    for _ in range(3):
        runtime.act(np.zeros(5), force=np.ones(6))
    assert policy.generated == [20, 20, 20]


def test_static_schedule_keeps_the_policys_k():
    # static-N: the policy's K, baseline mode, N = max_steps (below or above K).
    for n in (7, 30):
        policy = RecordingPolicy()
        runtime = FASARuntime(policy, FASAConfig(base_steps=20, mode="baseline", min_steps=1, max_steps=n))
        for _ in range(3):
            runtime.act(np.zeros(5), force=np.ones(6))
        assert policy.generated == [n, n, n]


def test_refuses_a_config_with_another_k():
    with pytest.raises(ValueError, match=r"base_steps=10 .* base_steps=20") as error:
        FASARuntime(RecordingPolicy(), FASAConfig(base_steps=10, mode="baseline", min_steps=1, max_steps=10))
    assert "\n" not in str(error.value)


class FlakyPolicy:
    """A real numpy policy whose sampler returns NaN (or inf) at the step counts in ``bad``."""

    base_steps = 10

    def __init__(self, bad=(), value=np.nan):
        self.bad, self.value, self.generated = set(bad), value, []

    def encode(self, observation):
        return Encoding(condition=observation, qpos=np.zeros(3), qvel=np.zeros(3), vision=np.ones(4))

    def generate(self, encoding, num_steps, generator=None):
        self.generated.append(num_steps)
        noise = generator.normal(size=(4, 2)) if generator is not None else np.zeros((4, 2))
        return np.full((4, 2), self.value) if num_steps in self.bad else noise + num_steps


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_actions_are_sampled_again_at_max_steps(value):
    # K = 10: the first request decides 8 steps (s_opt = 7.5).
    policy = FlakyPolicy(bad={8}, value=value)
    runtime = FASARuntime(policy)
    result = runtime.act(np.zeros(5), generator=np.random.default_rng(7))
    assert result.decision.steps == 8 and policy.generated == [8, 10]
    assert result.retried and result.steps == 10 and np.isfinite(result.actions).all()
    # The retry drew the noise the first sampling drew: a request decided at 10 steps gives the same chunk.
    np.testing.assert_array_equal(result.actions, np.random.default_rng(7).normal(size=(4, 2)) + 10)
    assert result.timing_ms["retry"] >= 0 and result.timing_ms["total"] >= result.timing_ms["denoise"]
    assert not runtime.act(np.zeros(5), generator=np.random.default_rng(7)).retried  # the next request: 6 steps


def test_actions_non_finite_twice_raise_naming_the_request():
    policy = FlakyPolicy()
    runtime = FASARuntime(policy)
    runtime.act(np.zeros(5))
    runtime.act(np.zeros(5))
    policy.bad = set(range(1, 11))
    with pytest.raises(FloatingPointError, match=r"request 2 .* at \d+ steps .* max_steps=10"):
        runtime.act(np.zeros(5))
    runtime.reset()
    with pytest.raises(FloatingPointError, match="request 0 "):
        runtime.act(np.zeros(5))
    assert policy.generated[-2:] == [8, 10]


def test_rejects_objects_that_are_not_policies():
    with pytest.raises(TypeError, match="FASAPolicy"):
        FASARuntime(object())


@pytest.mark.parametrize(
    ("chunk", "message"),
    [
        (
            lambda: __import__("torch").zeros(8, 2),
            r"request 0 since reset: generate returned a torch.Tensor of shape \(8, 2\)",
        ),
        (
            lambda: np.zeros((1, 8, 2)),
            r"request 0 since reset: generate returned a float64 numpy array of shape \(1, 8, 2\)",
        ),
        (lambda: np.zeros((8, 2), dtype=np.int64), "generate returned a int64 numpy array"),
        (lambda: [[0.0, 0.0]] * 8, "generate returned a builtins.list"),
    ],
)
def test_a_chunk_that_is_not_a_2d_float_array_is_a_one_line_error_naming_the_request(chunk, message):
    class Wrong(RecordingPolicy):
        def generate(self, encoding, num_steps, generator=None):
            return chunk()

    with pytest.raises(TypeError, match=message):
        FASARuntime(Wrong()).act(np.zeros(5))


def test_a_chunk_whose_shape_changes_is_refused_naming_both_shapes():
    class Growing(RecordingPolicy):
        def generate(self, encoding, num_steps, generator=None):
            return np.zeros((8 + len(self.generated), 2)) if self.generated.append(num_steps) is None else None

    runtime = FASARuntime(Growing())
    assert runtime.act(np.zeros(5)).actions.shape == (9, 2)
    with pytest.raises(
        ValueError,
        match=r"request 1 since reset: generate returned a chunk of shape \(10, 2\), "
        r"the policy's first chunk had \(9, 2\)",
    ):
        runtime.act(np.zeros(5))


def test_a_result_names_its_request_and_every_denoiser_call_the_retry_included():
    policy = FlakyPolicy(bad={8})
    runtime = FASARuntime(policy)
    first = runtime.act(np.zeros(5), generator=np.random.default_rng(7))
    second = runtime.act(np.zeros(5), generator=np.random.default_rng(7))
    assert (first.request, first.retried, first.steps, first.calls) == (0, True, 10, 8 + 10)
    assert (second.request, second.retried, second.steps, second.calls) == (1, False, 6, 6)
    assert second.timing_ms["retry"] == 0.0  # no second sampling
    runtime.reset()
    assert runtime.act(np.zeros(5)).request == 0


def test_a_request_sampled_elsewhere_gets_the_runtimes_decision_retry_and_error_text():
    """begin + offer (what fasa serve's batcher uses) against act, request for request: the same decisions,
    step counts, retries and error text, whoever samples."""
    acting, pending_side = FlakyPolicy(bad={8}), FlakyPolicy(bad={8})
    runtime, elsewhere = FASARuntime(acting), FASARuntime(pending_side)
    for _ in range(3):
        want = runtime.act(np.zeros(5), generator=np.random.default_rng(7))
        pending = elsewhere.begin(np.zeros(5))
        assert pending.steps == want.decision.steps and pending.decision == want.decision
        chunk = pending_side.generate(pending.encoding, pending.steps, np.random.default_rng(7))
        result = pending.offer(chunk, 1.5)
        if want.retried:
            assert result is None and pending.steps == elsewhere.config.max_steps  # the retry is due at max_steps
            chunk = pending_side.generate(pending.encoding, pending.steps, np.random.default_rng(7))
            result = pending.offer(chunk, 2.5)
            assert result.timing_ms["retry"] == 2.5
        np.testing.assert_array_equal(result.actions, want.actions)
        assert (result.request, result.steps, result.retried, result.calls) == (
            want.request,
            want.steps,
            want.retried,
            want.calls,
        )
        assert set(result.timing_ms) == set(want.timing_ms) and result.timing_ms["denoise"] == 1.5
        assert result.timing_ms["total"] >= result.timing_ms["encode"] + result.timing_ms["controller"]
        with pytest.raises(RuntimeError, match="already has its result"):
            pending.offer(chunk, 0.0)
    acting.bad = pending_side.bad = set(range(1, 11))
    with pytest.raises(FloatingPointError) as acted:
        runtime.act(np.zeros(5))
    pending = elsewhere.begin(np.zeros(5))
    assert pending.offer(np.full((4, 2), np.nan), 0.0) is None
    with pytest.raises(FloatingPointError) as offered:
        pending.offer(np.full((4, 2), np.inf), 0.0)
    assert str(offered.value) == str(acted.value) and str(acted.value).startswith("request 3 since reset")


def test_a_request_sampled_in_a_foreign_loop_is_timed_by_offer_and_named_as_the_runtime_says():
    """What the LeRobot adapter uses: begin(started=...) where its loop began the request before, offer without
    denoise_ms (it times each sampling itself), torch tensors checked as they are, and errors naming chunks."""
    torch = pytest.importorskip("torch")
    import time

    runtime = FASARuntime(FlakyPolicy(), request_name="chunk")
    began = time.perf_counter() - 1.0  # the loop's own part of the request: a second before begin
    pending = runtime.begin(np.zeros(5), started=began)
    assert pending.offer(torch.full((4, 2), np.nan)) is None and pending.steps == 10
    result = pending.offer(torch.ones(4, 2))
    assert isinstance(result.actions, torch.Tensor) and result.retried and result.steps == 10
    assert result.timing_ms["denoise"] >= 0 and result.timing_ms["retry"] >= 0
    assert result.timing_ms["total"] >= 1000 + result.timing_ms["denoise"] + result.timing_ms["retry"]
    pending = runtime.begin(np.zeros(5))
    assert pending.offer(torch.full((4, 2), np.inf)) is None
    with pytest.raises(FloatingPointError, match=r"^chunk 1 since reset sampled non-finite actions at 6 steps"):
        pending.offer(torch.full((4, 2), np.nan))
