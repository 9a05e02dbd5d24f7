"""Train the reference Diffusion Policy on motion-planned demonstrations, on a CPU.

Resumable: ``OUT/state.safetensors`` holds the model, its EMA, the optimizer moments,
the RNG state and the step (in one file, replaced atomically every ``checkpoint_every``
iterations), so a killed run started again with the same command continues where it
stopped. The EMA weights are exported to ``OUT/policy`` at the end.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from fasa.data.demos import demo_dir, load_demos, load_privileged_states, load_rgb_demos, rgb_demo_dir
from fasa.data.windows import action_chunks, window_indices
from fasa.policies.checkpoint import CheckpointError, load_tensors, save_tensors_atomic, write_json_atomic
from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from fasa.policies.diffusion_policy.modeling import MIN_STD
from fasa.policies.diffusion_policy.vision import random_shift

STATE_FILE = "state.safetensors"


@dataclass(frozen=True)
class TrainArgs:
    """Train a Diffusion Policy (state-based, or visuomotor with --obs-mode rgb) for one ManiSkill3 task."""

    task: str = "PickCube-v1"
    """ManiSkill3 env id whose demonstrations to train on."""
    demos: Path = Path("data/demos")
    """Root folder of `fasa data` (demonstrations are read from DEMOS/TASK)."""
    out: Path | None = None
    """Run folder; default runs/train/TASK."""
    num_demos: int | None = None
    """Train on the first N demonstrations only (default: all)."""
    iterations: int = 8000
    """Optimizer steps."""
    batch_size: int = 128
    """Windows per step (128 at ~0.75 s per step on one core of this project's CPU)."""
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup: int = 500
    """Linear learning-rate warm-up steps before the cosine decay."""
    ema_power: float = 0.75
    """EMA decay after n steps: min(ema_max, 1 - (1 + n) ** -ema_power)."""
    ema_max: float = 0.9999
    down_dims: tuple[int, ...] = (64, 128, 256)
    """U-Net channel widths (64, 128, 256 is ManiSkill3's baseline; ~4.4M parameters)."""
    obs_mode: str = "state"
    """state, or rgb: a visuomotor policy on the camera frames of `fasa data --obs-mode rgb`
    (its conv encoder trains with the denoiser; use a smaller --batch-size, e.g. 64)."""
    image_size: int = 64
    """Camera size of the rgb demonstrations (read from DEMOS/TASK/rgbSIZE)."""
    random_shift: int = 0
    """rgb only: shift each training sample's frames by up to this many pixels (4 is DrQ's
    setting for 84x84; 0 = none, as the first rgb run had)."""
    vision_feature_dim: int = 256
    """Width of an rgb policy's image feature (ManiSkill3's baseline: 256). The denoiser's
    FiLM layers grow with it: 256 makes a 12.9 MiB fp16 checkpoint, 64 a 9.5 MiB one."""
    encoder_keypoints: int = 0
    """rgb only: pool the encoder's last map with a spatial softmax of this many keypoints
    instead of flattening it (0, ManiSkill3's baseline). A keypoint moves with an object by
    construction, where a flattened map must learn each position from the demonstrations."""
    privileged_weight: float = 1.0
    """rgb only: weight of an auxiliary loss in which a linear head regresses the simulator's
    object, goal and tool poses (the state demonstrations' non-proprio part) from each frame's
    feature, so the encoder learns where things are; 0 = none, as the first rgb run had.
    Sampling never uses the head."""
    from_state_policy: Path | None = None
    """rgb only: build the visuomotor policy on this trained state policy of the same task
    (e.g. checkpoints/PickCube-v1): its denoiser stays frozen and conditions on the state it
    was trained on, whose camera-only dims (the object's pose) a linear head estimates from the
    encoder's feature and the rgb state. Only the encoder and head train, on the simulator's
    state as the target (no U-Net in the step: several times cheaper than end to end)."""
    checkpoint_every: int = 250
    seed: int = 0
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainArgs.{name} must be >= 1, got {getattr(self, name)}")
        if self.num_demos is not None and self.num_demos < 1:
            raise ValueError(f"TrainArgs.num_demos must be >= 1, got {self.num_demos=}")
        if self.random_shift < 0:
            raise ValueError(f"TrainArgs.random_shift must be >= 0 pixels, got {self.random_shift=}")
        if self.privileged_weight < 0:
            raise ValueError(f"TrainArgs.privileged_weight must be >= 0, got {self.privileged_weight=}")
        if self.obs_mode not in ("state", "rgb"):
            raise ValueError(f"TrainArgs.obs_mode must be 'state' or 'rgb', got {self.obs_mode=}")
        if self.from_state_policy is not None and self.obs_mode != "rgb":
            raise ValueError(f"TrainArgs.from_state_policy builds an rgb policy; got {self.obs_mode=}")
        if not 0 < self.ema_max < 1:
            raise ValueError(f"TrainArgs.ema_max must be in (0, 1), got {self.ema_max=}")

    def to_json(self) -> dict:
        """The args as args.json stores them (paths as strings, tuples as lists)."""
        return json.loads(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}))

    @property
    def run_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        return Path("runs/train") / (self.task if self.obs_mode == "state" else f"{self.task}-rgb{self.image_size}")

    @property
    def demo_folder(self) -> Path:
        if self.obs_mode == "rgb":
            return rgb_demo_dir(self.demos, self.task, self.image_size)
        return demo_dir(self.demos, self.task)


def request_motion_stats(observations: list[np.ndarray], policy: DiffusionPolicy) -> dict:
    """Median and std of FASA's MotionIndex over the demonstrations' action requests.

    A request happens every act_horizon steps; proprio is normalized as the policy does.
    These set ``motion_center``/``motion_scale`` of the `fasa-plus` mode.
    """
    from fasa.feedback import motion_index

    c = policy.config
    mean, std = policy.obs_mean.numpy(), policy.obs_std.numpy()
    j = c.num_joints
    values = []
    for obs in observations:
        normalized = (obs - mean) / std
        previous = None
        for t in range(0, len(obs) - 1, c.act_horizon):
            qpos, qvel = normalized[t, :j], normalized[t, j : 2 * j]
            values.append(motion_index(qpos, qvel, previous))
            previous = qpos
    return {"motion_median": float(np.median(values)), "motion_std": float(np.std(values)), "requests": len(values)}


class EMA:
    def __init__(self, model: torch.nn.Module, power: float, max_decay: float) -> None:
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}
        self.power, self.max_decay = power, max_decay

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        decay = min(self.max_decay, 1 - (1 + step) ** -self.power)
        for key, value in model.state_dict().items():
            if value.is_floating_point():
                self.shadow[key].mul_(decay).add_(value.detach(), alpha=1 - decay)
            else:
                self.shadow[key].copy_(value)


def _save_state(path: Path, model, ema: EMA, optimizer, step: int, meta: dict) -> None:
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"ema.{k}": v for k, v in ema.shadow.items()})
    opt = optimizer.state_dict()
    for index, state in opt["state"].items():
        for key, value in state.items():
            tensors[f"opt.{index}.{key}"] = torch.as_tensor(value)
    tensors["rng"] = torch.get_rng_state()
    metadata = {"step": str(step), "param_groups": json.dumps(opt["param_groups"]), "meta": json.dumps(meta)}
    save_tensors_atomic(path, tensors, metadata)


def _load_state(path: Path, model, ema: EMA, optimizer) -> tuple[int, dict]:
    from safetensors import safe_open

    tensors = load_tensors(path)
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
    if "step" not in metadata:
        raise CheckpointError(f"{path}: not a fasa training state (no step)")
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    ema.shadow = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("opt."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(metadata["param_groups"])})
    torch.set_rng_state(tensors["rng"])
    return int(metadata["step"]), json.loads(metadata.get("meta", "{}"))


def train(args: TrainArgs) -> Path:
    """Train (or resume) and export the EMA policy; returns the exported policy folder."""
    from diffusers.optimization import get_cosine_schedule_with_warmup
    from tqdm import tqdm

    if args.threads:
        torch.set_num_threads(args.threads)
    run = args.run_dir
    run.mkdir(parents=True, exist_ok=True)
    frames = privileged = full_states = None
    if args.obs_mode == "rgb":
        observations, frames, actions, demo_meta = load_rgb_demos(args.demo_folder)
        if args.from_state_policy is not None:
            full_states = load_privileged_states(args.demo_folder, demo_dir(args.demos, args.task))
        elif args.privileged_weight > 0:
            states = load_privileged_states(args.demo_folder, demo_dir(args.demos, args.task))
            privileged = [state[:, 2 * DiffusionPolicyConfig.num_joints :] for state in states]
    else:
        observations, actions, demo_meta = load_demos(args.demo_folder)
    if args.num_demos is not None:
        if args.num_demos > len(observations):
            raise ValueError(f"asked for {args.num_demos} demonstrations, {args.demo_folder} has {len(observations)}")
        observations, actions = observations[: args.num_demos], actions[: args.num_demos]
        frames = frames[: args.num_demos] if frames is not None else None
        privileged = privileged[: args.num_demos] if privileged is not None else None
        full_states = full_states[: args.num_demos] if full_states is not None else None

    stacked = np.concatenate(observations)
    torch.manual_seed(args.seed)
    targets = None  # per frame, what the auxiliary head regresses (normalized)
    if full_states is not None:
        model = _completing_policy(args, observations, full_states, stacked)
        config = model.config
        targets = model.estimation_targets(np.concatenate(full_states))
    else:
        config = DiffusionPolicyConfig(
            obs_dim=observations[0].shape[1],
            act_dim=actions[0].shape[1],
            down_dims=args.down_dims,
            image_size=args.image_size if args.obs_mode == "rgb" else None,
            vision_feature_dim=args.vision_feature_dim,
            encoder_keypoints=args.encoder_keypoints if args.obs_mode == "rgb" else 0,
            privileged_dim=privileged[0].shape[1] if privileged is not None else 0,
        )
        model = DiffusionPolicy(config, obs_mean=stacked.mean(0), obs_std=stacked.std(0))
        if privileged is not None:
            world = np.concatenate(privileged)
            targets = ((world - world.mean(0)) / np.maximum(world.std(0), MIN_STD)).astype(np.float32)
    frame_index, action_index, past_end = window_indices(
        [len(a) for a in actions], config.obs_horizon, config.pred_horizon, config.act_horizon
    )
    # windows of states and actions are small: materialize them; frames are gathered per batch
    obs_windows = torch.from_numpy(stacked[frame_index])
    action_windows = torch.from_numpy(action_chunks(actions, action_index, past_end, config.delta_action_dims))
    all_frames = torch.from_numpy(np.concatenate(frames)) if frames is not None else None
    privileged_windows = torch.from_numpy(targets[frame_index]) if targets is not None else None
    frame_index = torch.from_numpy(frame_index)
    scheduler = model.noise_scheduler("ddpm")
    trainable = [parameter for parameter in model.parameters() if parameter.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=args.lr, weight_decay=args.weight_decay)
    ema = EMA(model, args.ema_power, args.ema_max)

    state_path = run / STATE_FILE
    step, elapsed_before = 0, 0.0
    if state_path.exists():
        _check_resumable(run, args)
        step, meta = _load_state(state_path, model, ema, optimizer)
        elapsed_before = float(meta.get("train_seconds", 0.0))
        print(f"resuming {run} at step {step}/{args.iterations}")
    lr_schedule = get_cosine_schedule_with_warmup(optimizer, args.warmup, args.iterations, last_epoch=step - 1)
    write_json_atomic(run / "args.json", args.to_json())

    log = (run / "train_log.jsonl").open("a")
    started = time.time()
    model.train()
    with tqdm(total=args.iterations, initial=step, desc=f"train {args.task}", unit="it") as bar:
        while step < args.iterations:
            index = torch.randint(0, len(obs_windows), (args.batch_size,))
            batch_frames = None
            if all_frames is not None:
                batch_frames = random_shift(all_frames[frame_index[index]], args.random_shift)
            batch_privileged = privileged_windows[index] if privileged_windows is not None else None
            parts = model.losses(
                obs_windows[index],
                action_windows[index],
                scheduler,
                batch_frames,
                batch_privileged,
                args.privileged_weight,
                denoise=full_states is None,  # a completing policy's denoiser is frozen
            )
            loss = parts["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            lr_schedule.step()
            ema.update(model, step)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % 50 == 0:
                record = {"step": step, "loss": round(loss.item(), 6), "lr": lr_schedule.get_last_lr()[0]}
                record |= {key: round(value.item(), 6) for key, value in parts.items() if key != "loss"}
                log.write(json.dumps(record) + "\n")
                log.flush()
            if step % args.checkpoint_every == 0 or step == args.iterations:
                seconds = elapsed_before + time.time() - started
                _save_state(state_path, model, ema, optimizer, step, {"train_seconds": seconds})
    log.close()

    train_seconds = elapsed_before + time.time() - started
    policy = DiffusionPolicy(config)
    policy.load_state_dict(ema.shadow)
    policy.eval()
    export = run / "policy"
    extra = {
        "fasa_stats": request_motion_stats(observations, policy),
        "training": {
            "task": args.task,
            "obs_mode": args.obs_mode,
            "demonstrations": len(observations),
            "windows": len(obs_windows),
            "iterations": args.iterations,
            "batch_size": args.batch_size,
            "random_shift": args.random_shift,
            "privileged_weight": args.privileged_weight if privileged is not None else 0.0,
            "state_policy": str(args.from_state_policy) if full_states is not None else None,
            "train_seconds": round(train_seconds, 1),
            "torch_threads": torch.get_num_threads(),
            "demo_meta": demo_meta,
        },
    }
    policy.save(export, extra=extra)
    print(f"exported EMA policy to {export} ({train_seconds / 60:.1f} min of training)")
    return export


RESUME_MAY_CHANGE = ("iterations", "threads", "checkpoint_every", "out", "demos")
"""TrainArgs a resumed run may change: a longer run continues its cosine; the rest is bookkeeping."""


def _check_resumable(run: Path, args: TrainArgs) -> None:
    """Refuse to resume a run folder that was started with other settings (the weights would not fit)."""
    stored_path = run / "args.json"
    if not stored_path.exists():
        return
    stored = json.loads(stored_path.read_text())
    current, defaults = args.to_json(), TrainArgs().to_json()
    changed = [
        f"{key} {stored.get(key, defaults[key])!r} -> {value!r}"
        for key, value in current.items()
        if key not in RESUME_MAY_CHANGE and stored.get(key, defaults[key]) != value
    ]
    if changed:
        raise ValueError(
            f"{run} holds a run started with other settings ({'; '.join(changed)}); "
            "resume it with its own settings or train into a new --out"
        )


def _completing_policy(
    args: TrainArgs, observations: list[np.ndarray], full_states: list[np.ndarray], stacked: np.ndarray
) -> DiffusionPolicy:
    """The rgb policy on ``args.from_state_policy``'s frozen denoiser (untrained encoder and head)."""
    from fasa.data.demos import find_derived_dims, match_state_dims

    state_policy = DiffusionPolicy.load(args.from_state_policy)
    trained_on = getattr(state_policy, "extra", {}).get("training", {}).get("task")
    if trained_on not in (None, args.task):
        raise ValueError(f"{args.from_state_policy} was trained on {trained_on!r}, not {args.task!r}")
    if state_policy.config.uses_images or state_policy.config.obs_dim != full_states[0].shape[1]:
        raise ValueError(
            f"{args.from_state_policy} is not a state policy of {args.task}'s {full_states[0].shape[1]}-d state "
            f"(its obs_dim is {state_policy.config.obs_dim}, image_size {state_policy.config.image_size})"
        )
    completion, weight, bias = find_derived_dims(observations, full_states, match_state_dims(observations, full_states))
    print(
        f"state completion: of {len(completion)} state dims, {completion.count(-1)} come from the camera "
        f"and {completion.count(-2)} follow from them"
    )
    return DiffusionPolicy.completing(
        state_policy,
        completion,
        args.image_size,
        args.vision_feature_dim,
        stacked.mean(0),
        stacked.std(0),
        encoder_keypoints=args.encoder_keypoints,
        derived_map=(weight, bias),
    )


def main(args: TrainArgs) -> None:
    train(args)
