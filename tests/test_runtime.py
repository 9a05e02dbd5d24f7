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
    assert set(results[0].timing_ms) == {"encode", "controller", "denoise", "total"}
    assert results[0].timing_ms["total"] >= results[0].timing_ms["denoise"] >= 0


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


def test_rejects_objects_that_are_not_policies():
    with pytest.raises(TypeError, match="FASAPolicy"):
        FASARuntime(object())
