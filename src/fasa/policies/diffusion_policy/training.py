"""The steps of training a Diffusion Policy: data, model variant, optimization loop, export.

:func:`fasa.train.train` runs them in order. The optimization loop saves everything the next
step depends on (weights, EMA, optimizer moments, torch's and numpy's RNG states, the step),
so a run resumed from its state file ends with the weights of an uninterrupted run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from fasa.data.demos import demo_dir, load_demos, load_privileged_states, load_rgb_demos
from fasa.data.windows import WindowBatches
from fasa.errors import UsageError
from fasa.io import append_json_line, drop_torn_tail, read_json_lines
from fasa.policies.checkpoint import CheckpointError, load_tensors, save_tensors_atomic, write_json_atomic
from fasa.policies.completion import find_derived_dims, match_state_dims
from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.modeling import DiffusionPolicy
from fasa.policies.diffusion_policy.vision import random_shift
from fasa.policies.normalization import Normalizer

if TYPE_CHECKING:
    from fasa.policies.diffusion_policy.training_args import TrainArgs

LOG_EVERY = 50
"""Optimizer steps between two lines of train_log.jsonl."""


# -- data ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Demonstrations:
    """The episodes a run trains on, one array per episode."""

    observations: list[np.ndarray]
    """The states the policy observes (L+1, obs_dim)."""
    actions: list[np.ndarray]
    """(L, act_dim)."""
    meta: dict
    """The demo folder's meta.json."""
    frames: list[np.ndarray] | None = None
    """rgb: uint8 camera frames (L+1, H, W, 3)."""
    full_states: list[np.ndarray] | None = None
    """rgb with an auxiliary head: the flat simulator states of the same steps (L+1, D)."""
    tasks: tuple[str, ...] = ()
    """A suite's demonstrations: its tasks, whose one-hot ends every observation (in this order)."""

    def first(self, count: int) -> Demonstrations:
        def cut(episodes: list[np.ndarray] | None) -> list[np.ndarray] | None:
            return episodes[:count] if episodes is not None else None

        return Demonstrations(
            self.observations[:count], self.actions[:count], self.meta, cut(self.frames), cut(self.full_states)
        )


def load_demonstrations(args: TrainArgs) -> Demonstrations:
    """The demonstrations ``args`` asks for, with the simulator states where a head needs them."""
    from fasa.envs.registry import SUITES

    if args.task in SUITES:
        return _suite_demonstrations(args, SUITES[args.task])
    if args.obs_mode == "state":
        observations, actions, meta = load_demos(args.demo_folder)
        demos = Demonstrations(observations, actions, meta)
    else:
        observations, frames, actions, meta = load_rgb_demos(args.demo_folder)
        full_states = None
        if args.from_state_policy is not None or args.privileged_weight > 0:
            full_states = load_privileged_states(args.demo_folder, demo_dir(args.demos, args.task))
        demos = Demonstrations(observations, actions, meta, frames, full_states)
    if args.num_demos is not None:
        if args.num_demos > len(demos.observations):
            raise UsageError(
                f"asked for {args.num_demos} demonstrations, {args.demo_folder} has {len(demos.observations)}"
            )
        demos = demos.first(args.num_demos)
    return demos


def _suite_demonstrations(args: TrainArgs, tasks: tuple[str, ...]) -> Demonstrations:
    """Every task's demonstrations (the first ``num_demos`` of each), each observation followed by
    its task's one-hot among ``tasks``: one multi-task policy's training set."""
    from fasa.envs.metaworld import task_onehot

    if args.obs_mode != "state":
        raise UsageError(f"a suite ({args.task}) trains a state policy, got obs_mode={args.obs_mode!r}")
    observations, actions, metas = [], [], {}
    for task in tasks:
        folder = demo_dir(args.demos, task)
        task_obs, task_actions, metas[task] = load_demos(folder)
        if args.num_demos is not None:
            if args.num_demos > len(task_obs):
                raise UsageError(f"asked for {args.num_demos} demonstrations per task, {folder} has {len(task_obs)}")
            task_obs, task_actions = task_obs[: args.num_demos], task_actions[: args.num_demos]
        onehot = task_onehot(task, tasks)
        observations += [np.concatenate([obs, np.tile(onehot, (len(obs), 1))], axis=1) for obs in task_obs]
        actions += task_actions
    return Demonstrations(observations, actions, {"suite": args.task, "tasks": metas}, tasks=tuple(tasks))


def make_batches(model: DiffusionPolicy, demos: Demonstrations, targets: np.ndarray | None) -> WindowBatches:
    """The demonstrations' training windows in the shapes of the model's config."""
    c = model.config
    return WindowBatches(
        demos.observations,
        demos.actions,
        c.obs_horizon,
        c.pred_horizon,
        c.act_horizon,
        c.delta_action_dims,
        frames=demos.frames,
        targets=targets,
    )


# -- the model ------------------------------------------------------------------------------
def build_model(args: TrainArgs, demos: Demonstrations) -> tuple[DiffusionPolicy, np.ndarray | None]:
    """The untrained policy ``args`` asks for, and per frame (all episodes laid end to end) the
    normalized target of its auxiliary head (None without one).

    Four variants: a state policy; a visuomotor one; a visuomotor one whose head regresses the
    simulator's world state (``privileged_weight`` > 0); and one on a trained state policy's
    frozen denoiser (``from_state_policy``), whose head estimates the state dims only the camera shows.
    """
    if args.from_state_policy is not None:
        model = _completing_policy(args, demos)
        return model, model.estimation_targets(np.concatenate(demos.full_states))
    rgb = args.obs_mode == "rgb"
    world = None
    if demos.full_states is not None:
        world = np.concatenate([state[:, 2 * DiffusionPolicyConfig.num_joints :] for state in demos.full_states])
    config = DiffusionPolicyConfig(
        obs_dim=demos.observations[0].shape[1],
        act_dim=demos.actions[0].shape[1],
        down_dims=args.down_dims,
        **args.policy_fields(),
        image_size=args.image_size if rgb else None,
        vision_feature_dim=args.vision_feature_dim,
        encoder_keypoints=args.encoder_keypoints if rgb else 0,
        privileged_dim=world.shape[1] if world is not None else 0,
        task_embedding="onehot" if demos.tasks else None,
        tasks=demos.tasks,
    )
    observed = Normalizer.fit_by(np.concatenate(demos.observations), args.obs_norm)
    action_scale = Normalizer.fit_range(np.concatenate(demos.actions)) if args.action_norm == "minmax" else None
    model = DiffusionPolicy(config, obs_mean=observed.mean, obs_std=observed.std, action_scale=action_scale)
    return model, Normalizer.fit(world).normalize_array(world) if world is not None else None


def _completing_policy(args: TrainArgs, demos: Demonstrations) -> DiffusionPolicy:
    """The rgb policy on ``args.from_state_policy``'s frozen denoiser (untrained encoder and head)."""
    full_states = demos.full_states
    state_policy = DiffusionPolicy.load(args.from_state_policy)
    training = state_policy.extra.get("training", {})
    trained_on = training.get("task")
    if trained_on not in (None, args.task):
        raise UsageError(f"{args.from_state_policy} was trained on {trained_on!r}, not {args.task!r}")
    source_class = training.get("policy_class", "unet")
    if source_class != args.policy_class:
        # the frozen denoiser and its objective are the state policy's: the class must name them
        raise UsageError(
            f"{args.from_state_policy} is a {source_class} policy: pass --policy-class {source_class}, "
            f"got {args.policy_class=}"
        )
    if state_policy.config.uses_images or state_policy.config.obs_dim != full_states[0].shape[1]:
        raise UsageError(
            f"{args.from_state_policy} is not a state policy of {args.task}'s {full_states[0].shape[1]}-d state "
            f"(its obs_dim is {state_policy.config.obs_dim}, image_size {state_policy.config.image_size})"
        )
    observations = demos.observations
    completion, weight, bias = find_derived_dims(observations, full_states, match_state_dims(observations, full_states))
    print(
        f"state completion: of {len(completion)} state dims, {completion.count(-1)} come from the camera "
        f"and {completion.count(-2)} follow from them"
    )
    observed = Normalizer.fit(np.concatenate(observations))
    return DiffusionPolicy.completing(
        state_policy,
        completion,
        args.image_size,
        args.vision_feature_dim,
        observed.mean,
        observed.std,
        encoder_keypoints=args.encoder_keypoints,
        derived_map=(weight, bias),
    )


# -- the optimization loop ------------------------------------------------------------------
class EMA:
    """An exponential moving average of a model's state (buffers included): the exported weights."""

    def __init__(self, model: torch.nn.Module, power: float, max_decay: float, enabled: bool = True) -> None:
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}
        self.power, self.max_decay, self.enabled = power, max_decay, enabled

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        # disabled: the shadow follows the weights (decay 0), so the export is the last step's model
        decay = min(self.max_decay, 1 - (1 + step) ** -self.power) if self.enabled else 0.0
        for key, value in model.state_dict().items():
            if value.is_floating_point():
                self.shadow[key].mul_(decay).add_(value.detach(), alpha=1 - decay)
            else:
                self.shadow[key].copy_(value)


def save_training_state(
    path: Path, model: torch.nn.Module, ema: EMA, optimizer: torch.optim.Optimizer, step: int, meta: dict
) -> None:
    """Everything the next step depends on, as safetensors with a JSON header (no pickle)."""
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"ema.{k}": v for k, v in ema.shadow.items()})
    opt = optimizer.state_dict()
    for index, state in opt["state"].items():
        for key, value in state.items():
            tensors[f"opt.{index}.{key}"] = torch.as_tensor(value)
    tensors["rng"] = torch.get_rng_state()
    kind, keys, position, has_gauss, cached_gaussian = np.random.get_state()
    tensors["numpy_rng"] = torch.from_numpy(keys.astype(np.int64))
    metadata = {
        "step": str(step),
        "param_groups": json.dumps(opt["param_groups"]),
        "meta": json.dumps(meta),
        "numpy_rng": json.dumps([kind, int(position), int(has_gauss), float(cached_gaussian)]),
    }
    save_tensors_atomic(path, tensors, metadata)


def load_training_state(
    path: Path, model: torch.nn.Module, ema: EMA, optimizer: torch.optim.Optimizer
) -> tuple[int, dict]:
    """Restore what :func:`save_training_state` wrote; returns the step and the saved meta."""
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
    if "numpy_rng" in metadata:  # states written before it was saved: nothing in training drew from it
        kind, position, has_gauss, cached_gaussian = json.loads(metadata["numpy_rng"])
        keys = tensors["numpy_rng"].numpy().astype(np.uint32)
        np.random.set_state((kind, keys, position, has_gauss, cached_gaussian))
    return int(metadata["step"]), json.loads(metadata.get("meta", "{}"))


def keep_log_until(log: Path, step: int) -> None:
    """Drop the loss log's lines after ``step``: a run killed between two state saves logged steps it will train
    again (from its last state, or from 0 when it saved none), and the log must read as one run."""
    records, torn = read_json_lines(log)  # a line torn by the kill is dropped too
    kept = [record for record in records if record["step"] <= step]
    if torn or len(kept) != len(records):
        drop_torn_tail(log, kept)


def optimize(
    model: DiffusionPolicy, batches: WindowBatches, args: TrainArgs, state_path: Path, stop_after: int | None = None
) -> tuple[EMA, float]:
    """Run the optimizer to ``args.iterations`` steps, resuming from ``state_path`` where it
    exists; returns the EMA and the seconds trained in all sessions of the run. ``stop_after``:
    leave the loop after that many steps, its state saved, as a kill right after a checkpoint would."""
    from diffusers.optimization import get_cosine_schedule_with_warmup

    from fasa.progress import progress

    run = state_path.parent
    trainable = [parameter for parameter in model.parameters() if parameter.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=args.lr, weight_decay=args.weight_decay, betas=args.adam_betas)
    ema = EMA(model, args.ema_power, args.ema_max, enabled=args.ema)
    step, elapsed_before = 0, 0.0
    if state_path.exists():
        step, meta = load_training_state(state_path, model, ema, optimizer)
        elapsed_before = float(meta.get("train_seconds", 0.0))
        print(f"resuming {run} at step {step}/{args.iterations}")
    lr_schedule = get_cosine_schedule_with_warmup(optimizer, args.warmup, args.iterations, last_epoch=step - 1)
    write_json_atomic(run / "args.json", args.to_json())
    keep_log_until(run / "train_log.jsonl", step)
    denoise = model.config.state_completion is None  # a completing policy's denoiser is frozen
    last = args.iterations if stop_after is None else min(stop_after, args.iterations)

    started = time.time()
    model.train()
    with (
        (run / "train_log.jsonl").open("a") as log,
        progress(total=args.iterations, initial=step, desc=f"train {args.task}", unit="it") as bar,
    ):
        while step < last:
            batch = batches.sample(args.batch_size)
            frames = random_shift(batch.frames, args.random_shift) if batch.frames is not None else None
            parts = model.losses(batch.obs, batch.actions, frames, batch.targets, args.privileged_weight, denoise)
            loss = parts["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if args.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(trainable, args.grad_clip)
            optimizer.step()
            lr_schedule.step()
            ema.update(model, step)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % LOG_EVERY == 0:
                record = {"step": step, "loss": round(loss.item(), 6), "lr": lr_schedule.get_last_lr()[0]}
                record |= {key: round(value.item(), 6) for key, value in parts.items() if key != "loss"}
                append_json_line(log, record)  # on disk before the next state save: the log never lags it
            if step % args.checkpoint_every == 0 or step == last:
                seconds = elapsed_before + time.time() - started
                save_training_state(state_path, model, ema, optimizer, step, {"train_seconds": seconds})
    return ema, elapsed_before + time.time() - started


# -- export ---------------------------------------------------------------------------------
def request_motion_stats(observations: list[np.ndarray], policy: DiffusionPolicy) -> dict:
    """Median and std of FASA's MotionIndex over the demonstrations' action requests.

    A request happens every act_horizon steps; proprio is normalized as the policy normalizes it.
    These set ``motion_center``/``motion_scale`` of the `fasa-plus` mode.
    """
    from fasa.feedback import motion_index

    c = policy.config
    j = c.num_joints
    values = []
    for obs in observations:
        normalized = policy.normalizer.normalize_array(obs)
        previous = None
        for t in range(0, len(obs) - 1, c.act_horizon):
            qpos, qvel = normalized[t, :j], normalized[t, j : 2 * j]
            values.append(motion_index(qpos, qvel, previous))
            previous = qpos
    return {"motion_median": float(np.median(values)), "motion_std": float(np.std(values)), "requests": len(values)}


def export_policy(
    config: DiffusionPolicyConfig, ema: EMA, demos: Demonstrations, args: TrainArgs, windows: int, train_seconds: float
) -> Path:
    """Save the EMA weights as ``RUN/policy``, with FASA's statistics and how they were trained."""
    policy = DiffusionPolicy(config)
    policy.load_state_dict(ema.shadow)
    policy.eval()
    export = args.run_dir / "policy"
    extra = {
        "fasa_stats": request_motion_stats(demos.observations, policy),
        "training": {
            "task": args.task,
            "obs_mode": args.obs_mode,
            "policy_class": args.policy_class,
            "demonstrations": len(demos.observations),
            "windows": windows,
            "iterations": args.iterations,
            "batch_size": args.batch_size,
            "recipe": args.recipe_record(),
            "random_shift": args.random_shift,
            "privileged_weight": args.privileged_weight if config.privileged_dim else 0.0,
            "state_policy": str(args.from_state_policy) if config.state_completion is not None else None,
            "train_seconds": round(train_seconds, 1),
            "torch_threads": torch.get_num_threads(),
            "demo_meta": demos.meta,
        },
    }
    policy.save(export, extra=extra)
    return export
