"""`fasa ship`'s manifest repeats the training command that made the policy."""

from pathlib import Path

from fasa.ship import train_flags
from fasa.train import TrainArgs


def as_json(args: TrainArgs) -> dict:
    return args.to_json()


def test_the_train_command_repeats_what_left_its_default():
    assert train_flags(as_json(TrainArgs()), rgb=False) == ""
    changed = TrainArgs(lr=3e-4, down_dims=(16, 32, 64), out=Path("runs/x"), iterations=10)
    # iterations are stated anyway and the run folder names this machine's: neither repeats
    assert train_flags(as_json(changed), rgb=False) == " --lr 0.0003 --down-dims 16 32 64"


def test_an_rgb_command_always_states_its_encoder_settings():
    args = TrainArgs(obs_mode="rgb", from_state_policy=Path("checkpoints/PickCube-v1"))
    flags = train_flags(as_json(args), rgb=True)
    assert flags == (
        " --random-shift 0 --vision-feature-dim 256 --privileged-weight 1.0 --from-state-policy checkpoints/PickCube-v1"
    )


def test_older_runs_without_newer_flags_still_ship():
    newer = ("privileged_weight", "from_state_policy")
    old = {k: v for k, v in as_json(TrainArgs(obs_mode="rgb")).items() if k not in newer}
    assert train_flags(old, rgb=True) == " --random-shift 0 --vision-feature-dim 256"


def test_the_manifest_says_what_an_rgb_policy_is_made_of():
    from fasa.ship import describe_policy

    assert describe_policy({"image_size": None}, {}).startswith("diffusion_policy (state)")
    end_to_end = {"image_size": 64, "vision_feature_dim": 64, "encoder_keypoints": 0}
    assert "PlainConv encoder (flatten, 64-d feature), ConditionalUnet1D" in describe_policy(end_to_end, {})
    completing = end_to_end | {"encoder_keypoints": 32, "state_completion": [0, 1, -1, -1, -2]}
    text = describe_policy(completing, {"state_policy": "checkpoints/PickCube-v1"})
    assert "32 spatial-softmax keypoints" in text and "estimates the 2 state dims only the camera shows" in text
    assert "(1 more follow from them) for the frozen ConditionalUnet1D of checkpoints/PickCube-v1" in text


def test_the_manifest_names_a_new_class_by_its_network_and_objective():
    from fasa.ship import describe_policy
    from fasa.train import TrainArgs

    dit = {"image_size": None, **TrainArgs(policy_class="dit").policy_fields()}
    text = describe_policy(dit, {})
    assert "DiT (4 blocks, width 128, 4 heads; adaLN-Zero + cross-attention" in text
    assert "DDPM predicting the clean sample, squaredcos_cap_v2" in text and "ConditionalUnet1D" not in text
    flow = describe_policy({"image_size": None, **TrainArgs(policy_class="flow").policy_fields()}, {})
    assert "flow matching (velocity noise - actions, t = 0.001 + 0.999 Beta(1.5, 1) as pi0)" in flow
    uniform = TrainArgs(policy_class="flow", denoiser="unet1d", flow_time_alpha=1.0).policy_fields()
    assert "ConditionalUnet1D, flow matching (velocity noise - actions, t uniform)" in describe_policy(uniform, {})
    # the class is stated in the train command once, not repeated among the changed flags
    assert train_flags(as_json(TrainArgs(policy_class="flow", base_steps=32)), rgb=False) == " --base-steps 32"


def test_a_first_recipe_run_ships_a_command_that_says_so():
    assert train_flags(as_json(TrainArgs(recipe="first")), rgb=False) == " --recipe first"
    switches = ("recipe", "action_norm", "obs_norm", "grad_clip", "adam_betas", "ema", "step_embed_dim")
    before = {k: v for k, v in as_json(TrainArgs(recipe="first")).items() if k not in switches}
    assert train_flags(before, rgb=False) == " --recipe first"  # a run from before --recipe was the first recipe
    mixed = TrainArgs(recipe="first", action_norm="minmax")
    assert train_flags(as_json(mixed), rgb=False) == " --recipe first --action-norm minmax"
