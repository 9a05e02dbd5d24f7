"""fasa.adapters.lerobot against the real lerobot package (0.4.4, in .venv-lerobot: `make test-lerobot`).

Every policy is built from LeRobot's own config classes with random weights; nothing is downloaded
(SmolVLA's VLM backbone is a tiny SmolVLM made here from its transformers config, with a tokenizer
built in place). Step counts are proven by counting the denoiser's forwards with hooks of the test's own.
"""

from __future__ import annotations

import importlib.util
import os

if importlib.util.find_spec("lerobot") is not None:  # only in LeRobot's venv: the main suite keeps its env
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before lerobot loads huggingface_hub

import json  # noqa: E402
import math  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("lerobot")
torch = pytest.importorskip("torch")

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig  # noqa: E402
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy  # noqa: E402

from fasa import FASAConfig, FASAController, Feedback  # noqa: E402
from fasa.adapters.lerobot import FASALeRobotPolicy, wrap  # noqa: E402

STATE_DIM, ACTION_DIM, IMAGE = 4, 2, (3, 32, 32)
N_ACTION_STEPS = 4
SCHEDULERS = ["DDPM", "DDIM"]


# ---------------------------------------------------------------- helpers


class Counter:
    """Counts a module's forwards, per wrapper call."""

    def __init__(self, module):
        self.calls = 0
        self.handle = module.register_forward_hook(self._hook)

    def _hook(self, module, inputs, output):
        self.calls += 1

    def take(self) -> int:
        calls, self.calls = self.calls, 0
        return calls


def observations(count, seed=0, images=("observation.image",), language=False):
    """A deterministic episode: a random-walk state (normalized units) and fresh random camera frames."""
    generator = torch.Generator().manual_seed(seed)
    state = torch.zeros(1, STATE_DIM)
    for _ in range(count):
        state = state + 0.5 * torch.randn(1, STATE_DIM, generator=generator)
        batch = {"observation.state": state.clone()}
        for key in images:
            batch[key] = torch.rand(1, *IMAGE, generator=generator)
        if language:
            batch["observation.language.tokens"] = torch.tensor([[7, 8, 9, 10, 11]])
            batch["observation.language.attention_mask"] = torch.ones(1, 5, dtype=torch.bool)
        yield batch


def rollout(policy, batches, counter, **kwargs):
    """select_action over an episode: the actions and the denoiser forwards each call ran."""
    actions, calls = [], []
    for batch in batches:
        actions.append(policy.select_action(dict(batch), **kwargs))
        calls.append(counter.take())
    return actions, calls


def stacked(batch):
    """DiffusionPolicy.predict_action_chunk takes the cameras stacked, as its select_action passes them."""
    batch = dict(batch)
    batch["observation.images"] = torch.stack([batch["observation.image"]], dim=-4)
    return batch


def chunk_calls(calls):
    return [c for c in calls if c]


def diffusion_policy(scheduler="DDIM", steps=10, seed=0, **overrides):
    torch.manual_seed(seed)
    config = DiffusionConfig(
        input_features={
            "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=IMAGE),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        horizon=8,
        n_obs_steps=2,
        n_action_steps=N_ACTION_STEPS,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        spatial_softmax_num_keypoints=8,
        noise_scheduler_type=scheduler,
        num_inference_steps=steps,
        **overrides,
    )
    return DiffusionPolicy(config).eval()


def same_weights(reference, source):
    reference.load_state_dict(source.state_dict())
    return reference.eval()


def fixed(base_steps, steps):
    """A fixed-N schedule: FASA decides N on every chunk."""
    return FASAConfig(base_steps=base_steps, mode="baseline", min_steps=1, max_steps=steps)


def no_hooks_left(module, *names):
    return not any(name in vars(module) for name in names)


# ---------------------------------------------------------------- DiffusionPolicy


@pytest.mark.parametrize("scheduler", SCHEDULERS)
def test_diffusion_each_chunk_runs_fasas_decision(scheduler):
    policy = diffusion_policy(scheduler)
    fasa = FASALeRobotPolicy(policy)
    assert fasa.kind == "diffusion" and fasa.base_steps == 10 and fasa.fasa_config == FASAConfig(base_steps=10)
    unet = Counter(policy.diffusion.unet)
    encoder = Counter(policy.diffusion.rgb_encoder)
    features = []  # the image features the encoder produced, to replay FASA independently
    policy.diffusion.rgb_encoder.register_forward_hook(lambda m, i, out: features.append(out.detach().clone()))
    batches = list(observations(6 * N_ACTION_STEPS))
    _, calls = rollout(fasa, batches, unet)

    steps = [record.decision.steps for record in fasa.records]
    assert len(fasa.records) == 6
    assert chunk_calls(calls) == steps == [record.steps for record in fasa.records]
    assert [record.denoiser_calls for record in fasa.records] == steps
    assert len(set(steps)) > 1, "FASA should vary the step count over this episode"
    assert [i for i, c in enumerate(calls) if c] == list(range(0, len(batches), N_ACTION_STEPS))
    assert encoder.calls == 6  # one encoder forward per chunk (both observation steps in one batch)

    # The decisions are the core controller's on (normalized state, the current frame's image feature).
    controller = FASAController(FASAConfig(base_steps=10))
    for record, feature, batch in zip(fasa.records, features, batches[::N_ACTION_STEPS], strict=True):
        current = feature.reshape(1, 2, -1)[:, -1]  # (b s n) -> the current observation step
        expected = controller.step(
            Feedback(qpos=batch["observation.state"].numpy(), qvel=np.zeros(1), vision=current.numpy())
        )
        assert record.decision.steps == expected.steps
        assert record.decision.motion_index == pytest.approx(expected.motion_index)
        if expected.delta_vision is not None:
            assert record.decision.delta_vision == pytest.approx(expected.delta_vision)
    # Outside the wrapper's calls the policy is LeRobot's own again.
    assert policy.diffusion.num_inference_steps == 10
    assert no_hooks_left(policy.diffusion, "_prepare_global_conditioning", "conditional_sample")


def test_diffusion_config_change_after_construction_does_nothing():
    """Why the adapter hooks policy.diffusion: LeRobot copies num_inference_steps at construction."""
    policy = diffusion_policy("DDIM", steps=10)
    policy.config.num_inference_steps = 3
    unet = Counter(policy.diffusion.unet)
    _, calls = rollout(policy, observations(1), unet)
    assert calls == [10]


@pytest.mark.parametrize("scheduler", SCHEDULERS)
@pytest.mark.parametrize("steps", [3, 7])
def test_diffusion_equals_lerobot_at_a_fixed_step_count(scheduler, steps):
    source = diffusion_policy(scheduler, steps=10)
    # LeRobot's documented way to set the step count: DiffusionConfig.num_inference_steps.
    reference = same_weights(diffusion_policy(scheduler, steps=steps, seed=1), source)
    fasa = FASALeRobotPolicy(source, fixed(10, steps))
    batches = list(observations(3 * N_ACTION_STEPS, seed=3))

    torch.manual_seed(123)
    ours, our_calls = rollout(fasa, batches, Counter(source.diffusion.unet))
    torch.manual_seed(123)
    theirs, their_calls = rollout(reference, batches, Counter(reference.diffusion.unet))

    assert our_calls == their_calls and chunk_calls(our_calls) == [steps] * 3
    for a, b in zip(ours, theirs, strict=True):
        assert torch.equal(a, b)
    # ... and the chunks themselves, through predict_action_chunk.
    torch.manual_seed(5)
    chunk = fasa.predict_action_chunk(stacked(batches[-1]))
    torch.manual_seed(5)
    assert torch.equal(chunk, reference.predict_action_chunk(stacked(batches[-1])))
    assert chunk.shape == (1, N_ACTION_STEPS, ACTION_DIM)


def test_diffusion_action_queue_is_lerobots():
    wrapped_policy, bare = diffusion_policy(), diffusion_policy()
    fasa = FASALeRobotPolicy(wrapped_policy)
    bare_unet, our_unet = Counter(bare.diffusion.unet), Counter(wrapped_policy.diffusion.unet)
    for t, batch in enumerate(observations(2 * N_ACTION_STEPS + 1)):
        ours, theirs = fasa.select_action(dict(batch)), bare.select_action(dict(batch))
        assert ours.shape == theirs.shape == (1, ACTION_DIM)
        # A chunk is generated exactly when the queue is empty, and it is refilled with n_action_steps.
        assert bool(our_unet.take()) == bool(bare_unet.take()) == (t % N_ACTION_STEPS == 0)
        assert len(wrapped_policy._queues["action"]) == len(bare._queues["action"]) == N_ACTION_STEPS - 1 - t % 4
    assert len(fasa.records) == 3 and fasa.controller.t == 3

    fasa.reset()  # LeRobot's queues and FASA's episode start over
    assert len(wrapped_policy._queues["action"]) == 0 and fasa.controller.t == 0 and fasa.records == []
    fasa.select_action(next(observations(1)))
    # The first chunk of an episode again: alpha = 1 and no motion, so s_opt = (5 + 10) / 2 -> 8 steps.
    assert our_unet.take() == fasa.last.decision.steps == 8
    # predict_action_chunk leaves the action queue alone, as LeRobot's does.
    before = len(wrapped_policy._queues["action"])
    fasa.predict_action_chunk(stacked(next(observations(1))))
    assert len(wrapped_policy._queues["action"]) == before and len(fasa.records) == 2


ENGINE_TOLERANCE = 1e-5
"""#25's contract: an engine's actions within 1e-5 of LeRobot's own."""


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("scheduler", SCHEDULERS)
def test_diffusion_unet_through_an_engine_gives_lerobots_actions(engine, scheduler, tmp_path, monkeypatch, capsys):
    pytest.importorskip(engine)
    pytest.importorskip("onnxscript")
    monkeypatch.setenv("FASA_CACHE_DIR", str(tmp_path / "cache"))  # the export goes to this test's own cache
    source = diffusion_policy(scheduler, steps=10)
    reference = same_weights(diffusion_policy(scheduler, steps=10, seed=1), source)
    fasa = FASALeRobotPolicy(source, fixed(10, 10), engine=engine, threads=1)
    assert fasa.engine == engine  # asked for; built at the first chunk
    batches = list(observations(3 * N_ACTION_STEPS, seed=4))
    unet = source.diffusion.unet
    module = Counter(unet)

    torch.manual_seed(7)
    ours = [fasa.select_action(dict(batches[0]))]
    module.take()  # building the engine checks the graph against the module once
    ours += [fasa.select_action(dict(batch)) for batch in batches[1:]]
    torch.manual_seed(7)
    theirs = [reference.select_action(dict(batch)) for batch in batches]

    assert fasa.engine == engine and capsys.readouterr().err == ""  # no fallback
    assert module.take() == 0  # after that, LeRobot's own U-Net module never ran: the engine computed every call
    assert [record.denoiser_calls for record in fasa.records] == [10, 10, 10]
    difference = max(float((a - b).abs().max()) for a, b in zip(ours, theirs, strict=True))
    assert difference <= ENGINE_TOLERANCE
    assert source.diffusion.unet is unet  # outside the calls the policy holds its own U-Net again
    assert no_hooks_left(source.diffusion, "_prepare_global_conditioning", "conditional_sample")


def state_only_policy(seed=0, scheduler="DDIM", steps=10):
    """A DiffusionPolicy without a camera: the environment state beside the robot state."""
    torch.manual_seed(seed)
    config = DiffusionConfig(
        input_features={
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(6,)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        horizon=8,
        n_obs_steps=2,
        n_action_steps=N_ACTION_STEPS,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        noise_scheduler_type=scheduler,
        num_inference_steps=steps,
    )
    return DiffusionPolicy(config).eval()


def test_a_state_only_diffusion_policy_runs_through_an_engine(tmp_path, monkeypatch, capsys):
    """Without a camera the U-Net holds every parameter LeRobot reads the device from: still found during a call."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    monkeypatch.setenv("FASA_CACHE_DIR", str(tmp_path / "cache"))
    source = state_only_policy()
    reference = same_weights(state_only_policy(seed=1), source)
    fasa = FASALeRobotPolicy(source, fixed(10, 10), engine="onnxruntime", threads=1)
    batches = [
        dict(b, **{"observation.environment_state": torch.randn(1, 6, generator=torch.Generator().manual_seed(i))})
        for i, b in enumerate(observations(2 * N_ACTION_STEPS, images=()))
    ]
    torch.manual_seed(3)
    ours = [fasa.select_action(dict(b)) for b in batches]
    torch.manual_seed(3)
    theirs = [reference.select_action(dict(b)) for b in batches]
    assert fasa.engine == "onnxruntime" and capsys.readouterr().err == ""
    assert max(float((a - b).abs().max()) for a, b in zip(ours, theirs, strict=True)) <= ENGINE_TOLERANCE


def test_engine_mistakes_are_one_line_errors():
    with pytest.raises(Exception, match="--engine must be one of"):
        FASALeRobotPolicy(diffusion_policy(), engine="tensorrt")


def test_diffusion_nan_feedback_falls_back_to_max_steps():
    policy = diffusion_policy("DDIM", steps=10)
    fasa = FASALeRobotPolicy(policy, FASAConfig(base_steps=10, min_steps=2))
    unet = Counter(policy.diffusion.unet)
    batches = list(observations(3 * N_ACTION_STEPS))
    force = np.array([0.0, 0.0, 1.0])
    for batch in batches[: 2 * N_ACTION_STEPS]:
        fasa.select_action(dict(batch), force=force)
        unet.take()
    before = (fasa.controller.t, fasa.controller.s_min, fasa.controller.s_max)
    assert fasa.records[-1].decision.delta_force == pytest.approx(-1.0)  # the same force twice: cos = 1
    fasa.select_action(dict(batches[2 * N_ACTION_STEPS]), force=np.array([math.nan, 0.0, 1.0]))
    record = fasa.records[-1]
    assert record.decision.fallback and record.steps == 10 and unet.take() == 10
    assert (fasa.controller.t, fasa.controller.s_min, fasa.controller.s_max) == before  # state untouched

    strict = FASALeRobotPolicy(diffusion_policy(), FASAConfig(base_steps=10, on_invalid="raise"))
    with pytest.raises(ValueError, match="Feedback.force"):
        strict.select_action(next(observations(1)), force=[math.inf, 0.0, 0.0])
    # The failed call left the policy as LeRobot's: no hook, its own K.
    assert no_hooks_left(strict.policy.diffusion, "_prepare_global_conditioning", "conditional_sample")
    assert strict.policy.diffusion.num_inference_steps == 10


def test_diffusion_nan_chunk_is_resampled_at_max_steps_from_the_same_noise():
    policy = diffusion_policy("DDIM", steps=10)
    reference = same_weights(diffusion_policy("DDIM", steps=10, seed=1), policy)
    poisoned = {"left": 8}  # the first chunk decides 8 steps (alpha = 1, no motion yet): all of them NaN

    def poison(module, inputs, output):
        if poisoned["left"] > 0:
            poisoned["left"] -= 1
            return output * math.nan
        return output

    policy.diffusion.unet.register_forward_hook(poison)
    unet = Counter(policy.diffusion.unet)
    fasa = FASALeRobotPolicy(policy)
    batch = next(observations(1))
    torch.manual_seed(9)
    ours = fasa.select_action(dict(batch))
    record = fasa.last
    assert record.decision.steps == 8 and record.retried
    assert record.steps == record.denoiser_calls == 10 and unet.take() == 8 + 10
    assert torch.isfinite(ours).all()
    torch.manual_seed(9)  # the retry drew the noise a 10-step chunk of this request draws
    assert torch.equal(ours, reference.select_action(dict(batch)))

    poisoned["left"] = 10**6  # NaN at the retry too: an error naming the chunk, and the policy is left clean
    fasa.reset()
    with pytest.raises(FloatingPointError, match="chunk 0 since reset"):
        fasa.select_action(dict(batch))
    assert no_hooks_left(policy.diffusion, "_prepare_global_conditioning", "conditional_sample")


def test_chunks_are_the_runtimes_requests_with_its_shape_check_and_timing():
    """Each chunk goes through the wrapper's FASARuntime: its feedback shapes checked (one line naming the field and
    both shapes, the policy left clean), its timing the runtime's."""
    policy = diffusion_policy("DDIM", steps=10)
    fasa = FASALeRobotPolicy(policy)
    batches = list(observations(2 * N_ACTION_STEPS))
    fasa.select_action(dict(batches[0]), force=np.zeros(6))
    assert fasa.runtime.requests == 1 and fasa.runtime.controller is fasa.controller
    assert set(fasa.last.timing_ms) == {"encode", "controller", "denoise", "retry", "total"}
    assert fasa.last.timing_ms["total"] >= fasa.last.timing_ms["encode"] + fasa.last.timing_ms["denoise"]
    shapes = fasa.runtime.feedback_shapes.fixed
    assert (shapes["qpos"], shapes["qvel"], shapes["force"]) == ((STATE_DIM,), (STATE_DIM,), (6,))
    for _ in range(N_ACTION_STEPS - 1):  # the queue's actions: no chunk, no request, so no check
        fasa.select_action(dict(batches[0]), force=np.zeros(2))
    with pytest.raises(ValueError, match=r"^chunk 1 since reset: Feedback.force has shape \(3,\), .* had \(6,\)"):
        fasa.select_action(dict(batches[1]), force=np.zeros(3))
    assert no_hooks_left(policy.diffusion, "_prepare_global_conditioning", "conditional_sample")
    assert policy.diffusion.num_inference_steps == 10

    for force in (np.zeros(2), torch.zeros(1, 3)):  # 3 numbers per contact, 1-D (a batch's forces concatenated)
        fresh = FASALeRobotPolicy(diffusion_policy())
        with pytest.raises(ValueError, match=r"^chunk 0 since reset: Feedback.force must be 1-D") as error:
            fresh.select_action(dict(batches[0]), force=force)
        assert "\n" not in str(error.value) and fresh.records == []
    uneven = FASALeRobotPolicy(diffusion_policy(), joint_slice=slice(0, 3), velocity_slice=slice(3, 4))
    with pytest.raises(ValueError, match=r"Feedback.qvel must have qpos's shape \(3,\), got \(1,\)"):
        uneven.select_action(dict(batches[0]))
    with pytest.raises(TypeError, match="sampled by LeRobot's own loop"):
        fasa.runtime.act(None)


def test_diffusion_without_images_uses_the_environment_state():
    policy = state_only_policy(scheduler="DDPM", steps=20)
    fasa = FASALeRobotPolicy(policy, velocity_slice=slice(2, 4), joint_slice=[0, 1])
    unet = Counter(policy.diffusion.unet)
    env = [torch.randn(1, 6) for _ in range(2)]
    batches = [
        dict(b, **{"observation.environment_state": e}) for b, e in zip(observations(2, images=()), env, strict=True)
    ]
    _, calls = rollout(fasa, [batches[0]] * N_ACTION_STEPS + [batches[1]], unet)
    assert chunk_calls(calls) == [r.steps for r in fasa.records] and len(fasa.records) == 2
    # delta_vision is -cos of the two environment states (the feature is the condition less the robot state).
    expected = -float(torch.nn.functional.cosine_similarity(env[0], env[1]))
    assert fasa.records[1].decision.delta_vision == pytest.approx(expected, abs=1e-6)
    # MotionIndex = |state[2:4]| + |state[0:2] - previous state[0:2]|
    s0, s1 = (b["observation.state"][0].numpy() for b in batches)
    assert fasa.records[1].decision.motion_index == pytest.approx(
        np.linalg.norm(s1[2:4]) + np.linalg.norm(s1[:2] - s0[:2])
    )


def test_diffusion_two_cameras_with_their_own_encoders():
    cameras = ("observation.images.left", "observation.images.right")
    torch.manual_seed(0)
    config = DiffusionConfig(
        input_features={
            **{key: PolicyFeature(type=FeatureType.VISUAL, shape=IMAGE) for key in cameras},
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        horizon=8,
        n_obs_steps=2,
        n_action_steps=N_ACTION_STEPS,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        spatial_softmax_num_keypoints=8,
        use_separate_rgb_encoder_per_camera=True,
        noise_scheduler_type="DDIM",
        num_inference_steps=10,
    )
    policy = DiffusionPolicy(config).eval()
    fasa = FASALeRobotPolicy(policy)
    outputs = {key: [] for key in cameras}  # each encoder sees (batch x observation steps) frames of its camera
    for key, encoder in zip(cameras, policy.diffusion.rgb_encoder, strict=True):
        encoder.register_forward_hook(lambda m, i, out, key=key: outputs[key].append(out[-1].clone()))
    _, calls = rollout(fasa, observations(2 * N_ACTION_STEPS, images=cameras), Counter(policy.diffusion.unet))
    assert chunk_calls(calls) == [r.steps for r in fasa.records] and len(fasa.records) == 2
    # The feature is both cameras' current frames, concatenated: delta_vision is their cosine between chunks.
    current = [torch.cat([outputs[key][i] for key in cameras]) for i in range(2)]
    expected = -float(torch.nn.functional.cosine_similarity(current[0], current[1], dim=0))
    assert fasa.records[1].decision.delta_vision == pytest.approx(expected, abs=1e-6)


def test_wrapper_refuses_what_it_cannot_run():
    policy = diffusion_policy("DDIM", steps=10)
    with pytest.raises(ValueError, match="base_steps=16 differs from the policy's K=10"):
        FASALeRobotPolicy(policy, FASAConfig(base_steps=16))
    with pytest.raises(ValueError, match="num_train_timesteps=100"):
        FASALeRobotPolicy(policy, FASAConfig(base_steps=10, max_steps=101))
    with pytest.raises(TypeError, match="not a LeRobot policy FASA can drive"):
        FASALeRobotPolicy(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="observation.state"):
        FASALeRobotPolicy(policy).select_action({"observation.image": torch.rand(1, *IMAGE)})
    assert wrap(policy, mode="step_only").fasa_config.mode == "step_only"
    assert FASALeRobotPolicy(policy).config is policy.config  # LeRobot's attributes pass through


# ---------------------------------------------------------------- SmolVLA (a flow-matching VLA)

CAMERA = "observation.images.top"
SMOL_CHUNK, SMOL_ACTION_STEPS = 6, 3


def make_tiny_smolvlm(root):
    """A SmolVLM backbone directory made here: transformers' SmolVLM config at a tiny size and a word-level
    tokenizer with SmolVLM's special tokens. SmolVLA builds its VLM from this with random weights (it reads
    the config and the processor by name, which is all a hub download would have given it)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    special = ["<pad>", "<unk>", "<fake_token_around_image>", "<image>", "<global-img>", "<end_of_utterance>"]
    vocab = {token: i for i, token in enumerate(special + [f"w{i}" for i in range(58)])}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        pad_token="<pad>",
        unk_token="<unk>",
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "image_token": "<image>",
            "global_image_token": "<global-img>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
    )
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=4,
    )
    config = SmolVLMConfig(
        image_token_id=vocab["<image>"],
        scale_factor=2,
        text_config={
            "model_type": "llama",
            "vocab_size": len(vocab),
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 8,
        },
        vision_config={
            "hidden_size": 16,
            "intermediate_size": 32,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "image_size": IMAGE[1],
            "patch_size": 8,
        },
    )
    processor.save_pretrained(root)
    config.save_pretrained(root)
    return root


@pytest.fixture(scope="module")
def smolvlm(tmp_path_factory):
    return str(make_tiny_smolvlm(tmp_path_factory.mktemp("smolvlm")))


def smolvla_policy(backbone, steps=10, seed=0):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    torch.manual_seed(seed)
    config = SmolVLAConfig(
        vlm_model_name=backbone,
        load_vlm_weights=False,
        input_features={
            CAMERA: PolicyFeature(type=FeatureType.VISUAL, shape=IMAGE),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        chunk_size=SMOL_CHUNK,
        n_action_steps=SMOL_ACTION_STEPS,
        max_state_dim=8,
        max_action_dim=8,
        resize_imgs_with_padding=IMAGE[1:],
        num_vlm_layers=2,
        num_steps=steps,
    )
    return SmolVLAPolicy(config).eval()


def smol_episode(count, seed=0):
    return list(observations(count, seed=seed, images=(CAMERA,), language=True))


def test_smolvla_each_chunk_runs_fasas_decision(smolvlm):
    policy = smolvla_policy(smolvlm)
    fasa = FASALeRobotPolicy(policy)
    assert fasa.kind == "smolvla" and fasa.base_steps == 10
    euler = Counter(policy.model.action_out_proj)  # one velocity per Euler step
    vlm = policy.model.vlm_with_expert.get_vlm_model()
    vision = Counter(vlm.vision_model)
    tokens = []  # the image tokens the VLM produced, to replay FASA independently
    vlm.connector.register_forward_hook(lambda m, i, out: tokens.append(out.detach().float().mean(dim=1)))
    batches = smol_episode(6 * SMOL_ACTION_STEPS)
    _, calls = rollout(fasa, batches, euler)

    steps = [record.decision.steps for record in fasa.records]
    assert len(steps) == 6 and chunk_calls(calls) == steps == [r.denoiser_calls for r in fasa.records]
    assert len(set(steps)) > 1, "FASA should vary the step count over this episode"
    assert [i for i, c in enumerate(calls) if c] == list(range(0, len(batches), SMOL_ACTION_STEPS))
    assert vision.calls == 6  # one vision-encoder forward per chunk, none for FASA

    controller = FASAController(FASAConfig(base_steps=10))
    for record, feature, batch in zip(fasa.records, tokens, batches[::SMOL_ACTION_STEPS], strict=True):
        expected = controller.step(
            Feedback(qpos=batch["observation.state"].numpy(), qvel=np.zeros(1), vision=feature.numpy())
        )
        assert record.decision.steps == expected.steps
        if expected.delta_vision is not None:
            assert record.decision.delta_vision == pytest.approx(expected.delta_vision)
    assert policy.config.num_steps == 10  # LeRobot's own setting again outside the wrapper's calls
    assert no_hooks_left(policy.model, "embed_prefix", "sample_actions", "denoise_step")


@pytest.mark.parametrize("steps", [3])
def test_smolvla_equals_lerobot_at_a_fixed_step_count(smolvlm, steps):
    source = smolvla_policy(smolvlm, steps=10)
    reference = same_weights(smolvla_policy(smolvlm, steps=steps, seed=1), source)  # config.num_steps: documented
    fasa = FASALeRobotPolicy(source, fixed(10, steps))
    batches = smol_episode(2 * SMOL_ACTION_STEPS, seed=4)

    torch.manual_seed(321)
    ours, our_calls = rollout(fasa, batches, Counter(source.model.action_out_proj))
    torch.manual_seed(321)
    theirs, their_calls = rollout(reference, batches, Counter(reference.model.action_out_proj))
    assert our_calls == their_calls and chunk_calls(our_calls) == [steps] * 2
    for a, b in zip(ours, theirs, strict=True):
        assert torch.equal(a, b)
    torch.manual_seed(8)
    chunk = fasa.predict_action_chunk(dict(batches[0]))
    torch.manual_seed(8)
    assert torch.equal(chunk, reference.predict_action_chunk(dict(batches[0])))
    assert chunk.shape == (1, SMOL_CHUNK, ACTION_DIM)


def test_smolvla_action_queue_and_fallback(smolvlm):
    wrapped_policy, bare = smolvla_policy(smolvlm), smolvla_policy(smolvlm)
    fasa = FASALeRobotPolicy(wrapped_policy)
    ours, theirs = Counter(wrapped_policy.model.action_out_proj), Counter(bare.model.action_out_proj)
    for t, batch in enumerate(smol_episode(2 * SMOL_ACTION_STEPS)):
        fasa.select_action(dict(batch), force=np.ones(3))
        bare.select_action(dict(batch))
        assert bool(ours.take()) == bool(theirs.take()) == (t % SMOL_ACTION_STEPS == 0)
        expected = SMOL_ACTION_STEPS - 1 - t % SMOL_ACTION_STEPS
        assert len(wrapped_policy._queues["action"]) == len(bare._queues["action"]) == expected
    before = (fasa.controller.t, fasa.controller.s_min, fasa.controller.s_max)
    fasa.select_action(smol_episode(1)[0], force=np.array([1.0, math.nan, 1.0]))
    assert fasa.last.decision.fallback and ours.take() == fasa.last.steps == 10
    assert (fasa.controller.t, fasa.controller.s_min, fasa.controller.s_max) == before
    fasa.reset()
    assert len(wrapped_policy._queues["action"]) == 0 and fasa.controller.t == 0


# ---------------------------------------------------------------- pi0 / pi0.5, with a stand-in backbone
# LeRobot 0.4.4 builds pi0's and pi0.5's PaliGemma (2B + 300M parameters, no smaller variant) only with its
# own transformers fork (`lerobot[pi]`, a git branch: not on PyPI), which PI0Pytorch checks for. These tests
# put a small stand-in where PaliGemma goes and keep the rest LeRobot's own: PI0Policy / PI05Policy with
# their queues, image preprocessing, embed_prefix, embed_suffix, denoise_step and sample_actions' Euler loop.


class StandInPaliGemma(torch.nn.Module):
    """Stands where PaliGemmaWithExpertModel goes: patch embedding, token embedding, prefix-to-suffix mixing."""

    def __init__(self, vlm_config, action_expert_config, *args, **kwargs):
        from types import SimpleNamespace

        super().__init__()
        width, expert = vlm_config.width, action_expert_config.width
        self.patches = torch.nn.Conv2d(3, width, kernel_size=8, stride=8)
        self.tokens = torch.nn.Embedding(64, width)
        self.mix, self.out = torch.nn.Linear(width, expert), torch.nn.Linear(expert, expert)
        self.paligemma = SimpleNamespace(language_model=SimpleNamespace(config=SimpleNamespace()))
        self.gemma_expert = SimpleNamespace(model=SimpleNamespace(config=SimpleNamespace()))

    def embed_image(self, image):
        return self.patches(image).flatten(2).transpose(1, 2)

    def embed_language_tokens(self, tokens):
        return self.tokens(tokens)

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None, **kwargs):
        prefix, suffix = inputs_embeds
        if suffix is None:  # the prefix pass: its 'KV cache' is the pooled prefix
            return [prefix, None], self.mix(prefix.mean(dim=1, keepdim=True))
        return [None, torch.tanh(self.out(suffix + past_key_values))], None


@pytest.fixture
def stand_in_pi(monkeypatch):
    import sys
    import types

    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi05 import modeling_pi05

    check = types.ModuleType("transformers.models.siglip.check")
    check.check_whether_transformers_replace_is_installed_correctly = lambda: True
    monkeypatch.setitem(sys.modules, "transformers.models.siglip.check", check)
    for module in (modeling_pi0, modeling_pi05):
        tiny = module.GemmaConfig(width=16, depth=1, mlp_dim=32, num_heads=1, num_kv_heads=1, head_dim=16)
        monkeypatch.setattr(module, "PaliGemmaWithExpertModel", StandInPaliGemma)
        monkeypatch.setattr(module, "get_gemma_config", lambda variant, tiny=tiny: tiny)


def pi_policy(variant, steps=10, seed=0):
    if variant == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy as Policy
    else:
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as Policy
    torch.manual_seed(seed)
    config = Config(
        input_features={
            CAMERA: PolicyFeature(type=FeatureType.VISUAL, shape=IMAGE),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        chunk_size=SMOL_CHUNK,
        n_action_steps=SMOL_ACTION_STEPS,
        max_state_dim=8,
        max_action_dim=8,
        image_resolution=IMAGE[1:],
        num_inference_steps=steps,
    )
    return Policy(config).eval()


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_pi_flow_steps_follow_fasa_and_equal_lerobot(stand_in_pi, variant):
    policy = pi_policy(variant)
    fasa = FASALeRobotPolicy(policy)
    assert fasa.kind == "pi0" and fasa.base_steps == 10
    euler, images = Counter(policy.model.action_out_proj), Counter(policy.model.paligemma_with_expert.patches)
    batches = smol_episode(5 * SMOL_ACTION_STEPS)
    _, calls = rollout(fasa, batches, euler)
    steps = [record.decision.steps for record in fasa.records]
    assert len(steps) == 5 and chunk_calls(calls) == steps == [r.denoiser_calls for r in fasa.records]
    assert len(set(steps)) > 1 and images.calls == 5  # one image embedding per chunk
    assert no_hooks_left(policy.model, "embed_prefix", "sample_actions", "denoise_step")

    # At a fixed step count: LeRobot's own select_action with config.num_inference_steps (documented) set.
    reference = same_weights(pi_policy(variant, steps=4, seed=1), policy)
    fixed_fasa = FASALeRobotPolicy(policy, fixed(10, 4))
    fixed_fasa.reset()
    torch.manual_seed(11)
    ours, our_calls = rollout(fixed_fasa, batches[:6], euler)
    torch.manual_seed(11)
    theirs, their_calls = rollout(reference, batches[:6], Counter(reference.model.action_out_proj))
    assert our_calls == their_calls and chunk_calls(our_calls) == [4, 4]
    for a, b in zip(ours, theirs, strict=True):
        assert torch.equal(a, b)


# ---------------------------------------------------------------- fasa export-lerobot and the LeRobot eval seam

MS_STATE, MS_ACTION = 42, 4  # ManiSkill3 PickCube-v1: qpos 9, qvel 9, then 24 of grasp flag, poses and goal


def tiny_demos(lengths=(5, 3, 7), seed=0):
    rng = np.random.default_rng(seed)
    observations = [rng.normal(size=(n + 1, MS_STATE)).astype(np.float32) for n in lengths]
    actions = [rng.uniform(-1, 1, size=(n, MS_ACTION)).astype(np.float32) for n in lengths]
    return observations, actions


def test_export_lerobot_round_trips_through_lerobots_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from fasa.adapters.lerobot_dataset import EXPORT_META, export_episodes

    observations, actions = tiny_demos()
    out = tmp_path / "ds"
    summary = export_episodes(observations, actions, out, task="PickCube-v1", repo_id="local/test", fps=20)
    assert summary["episodes"] == 3 and summary["frames"] == 15
    assert json.loads((out / "meta" / EXPORT_META).read_text())["frames"] == 15

    dataset = LeRobotDataset("local/test", root=out)
    assert dataset.num_episodes == 3 and len(dataset) == 15 and dataset.fps == 20
    assert dataset.features["observation.state"]["names"][:2] == ["qpos.0", "qpos.1"]
    assert dataset.features["observation.environment_state"]["shape"] == (24,)
    index = 0
    for episode, (obs, act) in enumerate(zip(observations, actions, strict=True)):
        for t in range(len(act)):  # frame t = (observation t, action t); the last observation has no action
            frame = dataset[index]
            assert int(frame["episode_index"]) == episode and int(frame["frame_index"]) == t
            assert np.array_equal(frame["observation.state"].numpy(), obs[t, :18])
            assert np.array_equal(frame["observation.environment_state"].numpy(), obs[t, 18:])
            assert np.array_equal(frame["action"].numpy(), act[t])
            assert frame["task"] == "Grasp the red cube and move it to the goal position."
            index += 1
    with pytest.raises(Exception, match="exists"):
        export_episodes(observations, actions, out, task="PickCube-v1", repo_id="local/test")


def test_export_lerobot_command_reads_fasa_data_demos(tmp_path, capsys):
    h5py = pytest.importorskip("h5py", reason="`make lerobot-sim` installs it in .venv-lerobot")
    pytest.importorskip("tyro", reason="fasa's CLI: `make lerobot-sim` installs it in .venv-lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from fasa.cli import main

    observations, actions = tiny_demos((4, 6), seed=1)
    folder = tmp_path / "demos" / "PickCube-v1"
    folder.mkdir(parents=True)
    name = "motionplanning.state.pd_ee_delta_pos.physx_cpu"
    with h5py.File(folder / f"{name}.h5", "w") as file:
        for i, (obs, act) in enumerate(zip(observations, actions, strict=True)):
            file.create_dataset(f"traj_{i}/obs", data=obs)
            file.create_dataset(f"traj_{i}/actions", data=act)
    episodes = [{"episode_id": i, "success": True} for i in range(2)]
    (folder / f"{name}.json").write_text(json.dumps({"episodes": episodes}))
    (folder / "meta.json").write_text(json.dumps({"file": f"{name}.h5", "converted": 2, "request": {"n": 2}}))
    out = tmp_path / "lerobot"
    main(["export-lerobot", "--demos", str(tmp_path / "demos"), "--out", str(out), "--max-episodes", "1"])
    assert "1 episodes, 4 frames" in capsys.readouterr().out
    dataset = LeRobotDataset("local/PickCube-v1", root=out)
    assert len(dataset) == 4
    assert np.array_equal(dataset[3]["observation.environment_state"].numpy(), observations[0][3, 18:])
    assert json.loads((out / "meta" / "fasa_export.json").read_text())["source"]["converted"] == 2


class ToyEnv:
    """A deterministic stand-in for a ManiSkill3 PickCube env behind fasa's EnvAdapter: the state drifts with the
    action, success never comes, the episode ends at the horizon."""

    def __new__(cls, horizon=20):
        from fasa.envs.base import EnvAdapter, Step

        class _Toy(EnvAdapter):
            family, task, max_episode_steps, uses_images = "toy", "PickCube-v1", horizon, False
            obs_dim, act_dim = MS_STATE, MS_ACTION

            def reset(self, seed):
                self.t, self.state = 0, np.random.default_rng(seed).normal(size=MS_STATE).astype(np.float32)
                self.actions = []
                return self.state.copy()

            def step(self, action):
                self.actions.append(np.asarray(action, dtype=np.float64).copy())
                self.t += 1
                self.state = self.state + 0.1 * np.resize(action, MS_STATE).astype(np.float32)
                return Step(self.state.copy(), False, self.t >= horizon)

            def observation(self):
                return self.state.copy()

            def force(self):
                return np.full(6, 0.1 * self.t)

            def qpos_qvel(self):
                return self.state[:9].astype(np.float64), self.state[9:18].astype(np.float64)

        return _Toy()


@pytest.fixture(scope="module")
def saved_lerobot_policy(tmp_path_factory):
    """A random LeRobot DiffusionPolicy of the export's features, saved as lerobot-train saves one."""
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(0)
    config = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(18,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(24,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(MS_ACTION,))},
        horizon=8,
        n_obs_steps=2,
        n_action_steps=N_ACTION_STEPS,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        device="cpu",
    )
    config.normalization_mapping = {**config.normalization_mapping, "ENV": config.normalization_mapping["STATE"]}
    stats = {
        key: {"min": -2 * torch.ones(n), "max": 2 * torch.ones(n), "mean": torch.zeros(n), "std": torch.ones(n)}
        for key, n in (("observation.state", 18), ("observation.environment_state", 24), ("action", MS_ACTION))
    }
    folder = tmp_path_factory.mktemp("lerobot") / "pretrained_model"
    DiffusionPolicy(config).save_pretrained(folder)
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


def test_lerobot_eval_episode_runs_fasas_steps_with_paired_noise(saved_lerobot_policy):
    from fasa.adapters.lerobot_eval import load_policy, run_episode
    from fasa.modes import mode_config

    setup = load_policy(saved_lerobot_policy, "ddim", 8)
    assert setup.policy.config.noise_scheduler_type == "DDIM" and setup.policy.diffusion.num_inference_steps == 8
    env = ToyEnv(horizon=20)
    unet = Counter(setup.policy.diffusion.unet)
    stats = {"motion_median": 1.0, "motion_std": 0.5}

    base = run_episode(setup, mode_config("baseline", 8, stats), env, seed=3)
    assert base.env_steps == 20 and not base.success
    assert base.steps == [8] * 5 and unet.take() == 40  # one request per N_ACTION_STEPS env steps
    base_actions = np.array(env.actions)
    again = run_episode(setup, mode_config("baseline", 8, stats), env, seed=3)
    assert again.steps == base.steps and np.array_equal(np.array(env.actions), base_actions)  # paired noise
    unet.take()

    plus = run_episode(setup, mode_config("fasa-plus", 8, stats), env, seed=3)
    assert unet.take() == sum(plus.steps) and len(plus.steps) == 5
    assert plus.force_norm[1] == pytest.approx(np.linalg.norm(np.full(6, 0.1 * N_ACTION_STEPS)))
    assert all(np.isfinite(plus.motion_index)) and plus.delta_vision[0] is None

    static = run_episode(setup, mode_config("static-3", 8, stats), env, seed=3)
    assert static.steps == [3] * 5

    # The same chunk as LeRobot's own select_action at 3 DDIM steps with the same seed, through its processors.
    from fasa.adapters.lerobot_eval import observation
    from fasa.eval.rollout import request_seed

    own = load_policy(saved_lerobot_policy, "ddim", 3)
    state = env.reset(3)
    torch.manual_seed(request_seed(3, 0))
    with torch.inference_mode():
        first = own.postprocessor(own.policy.select_action(own.preprocessor(observation(state))))
    run_episode(setup, mode_config("static-3", 8, stats), env, seed=3)
    assert np.allclose(env.actions[0], first.numpy().reshape(-1), atol=1e-6)


def test_eval_policy_format_lerobot_runs_the_harness(saved_lerobot_policy, tmp_path, monkeypatch):
    pytest.importorskip("tyro", reason="fasa's CLI: `make lerobot-sim` installs it in .venv-lerobot")
    import fasa.envs.registry as registry
    from fasa.cli import main

    (saved_lerobot_policy / "fasa_stats.json").write_text(json.dumps({"motion_median": 1.0, "motion_std": 0.5}))
    monkeypatch.setattr(registry, "make_adapter", lambda task, **options: ToyEnv(horizon=12))
    out = tmp_path / "run"
    argv = ["eval", "--policy", str(saved_lerobot_policy), "--policy-format", "lerobot", "--sampler", "ddim"]
    argv += ["--base-steps", "6", "--episodes", "2", "--modes", "baseline", "fasa-plus", "static-match:fasa-plus"]
    main([*argv, "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy_format"] == "lerobot" and summary["engine"] == "eager" and summary["base_steps"] == 6
    assert summary["modes"]["baseline"]["mean_steps"] == 6 and summary["modes"]["baseline"]["requests"] == 6
    run = json.loads((out / "run.json").read_text())
    assert run["policy_format"] == "lerobot"
    lines = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(lines) == 6 and {line["seed"] for line in lines} == {1000, 1001}


def test_the_lerobot_engine_timing_runs_and_records_equal_chunks(tmp_path, monkeypatch):
    """`python -m fasa.bench.lerobot_engine` at a tiny budget: the committed PickCube config, two DDIM steps."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from fasa.bench.lerobot_engine import main as timing

    monkeypatch.setenv("FASA_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "lerobot.json"
    report = timing(["--schedules", "DDIM:2", "--engines", "onnxruntime", "--rounds", "3", "--out", str(out)])
    assert json.loads(out.read_text()) == report
    (row,) = report["results"]
    assert set(row["median_ms"]) == {"lerobot", "fasa-eager", "fasa-onnxruntime"}
    assert row["engine_running"]["fasa-onnxruntime"] == "onnxruntime"
    assert row["max_abs_difference"]["fasa-eager"] == 0.0 and row["max_abs_difference"]["fasa-onnxruntime"] <= 1e-5
    assert all(len(times) == 3 for times in row["all_ms"].values())


def test_eval_policy_format_lerobot_runs_its_unet_through_an_engine(saved_lerobot_policy, tmp_path, monkeypatch):
    """`fasa eval --policy-format lerobot --engine onnxruntime`: the same episodes as LeRobot's own module."""
    pytest.importorskip("tyro", reason="fasa's CLI: `make lerobot-sim` installs it in .venv-lerobot")
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    import fasa.envs.registry as registry
    from fasa.cli import main

    monkeypatch.setenv("FASA_CACHE_DIR", str(tmp_path / "cache"))
    (saved_lerobot_policy / "fasa_stats.json").write_text(json.dumps({"motion_median": 1.0, "motion_std": 0.5}))
    monkeypatch.setattr(registry, "make_adapter", lambda task, **options: ToyEnv(horizon=12))
    argv = ["eval", "--policy", str(saved_lerobot_policy), "--policy-format", "lerobot", "--sampler", "ddim"]
    argv += ["--base-steps", "6", "--episodes", "2", "--modes", "baseline", "static-3"]
    runs = {}
    for engine in ("eager", "onnxruntime"):
        main([*argv, "--engine", engine, "--out", str(tmp_path / engine)])
        runs[engine] = [json.loads(x) for x in (tmp_path / engine / "episodes.jsonl").read_text().splitlines()]
        summary = json.loads((tmp_path / engine / "summary.json").read_text())
        assert summary["engine"] == engine and {line["engine"] for line in runs[engine]} == {engine}
    keys = ("mode", "episode", "seed", "success", "env_steps", "steps")
    assert [{k: x[k] for k in keys} for x in runs["eager"]] == [{k: x[k] for k in keys} for x in runs["onnxruntime"]]
    with pytest.raises(SystemExit):
        main([*argv, "--trace", "True", "--out", str(tmp_path / "traced")])
