"""`fasa timing-costs`: what the experiments pay outside the denoiser, each measured interleaved in one
process so that a shared machine's drift hits both sides alike.

- ``train-speed``: training iterations per second of each policy class (to size a training run:
  iterations = seconds x it/s);
- ``render``: a ManiSkill3 env step with the camera rendered on the CPU against a state-only step;
- ``reset``: ManiSkill3's reset with the scene rebuilt (rollout 2) against a plain reset;
- ``denoiser-latency``: a denoiser call of the shipped U-Net against the DiTs' (:mod:`fasa.bench.denoiser_latency`);
- ``ray-scaling``: `fasa eval --backend ray` on 1 and on 2 CPUs (:mod:`fasa.bench.ray_scaling`).

Each writes one JSON file that records the machine and the command that made it.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from fasa.bench.checks import at_least_one, machine_line
from fasa.bench.denoiser_latency import DenoiserLatencyArgs, denoiser_latency
from fasa.bench.ray_scaling import RayScalingArgs, ray_scaling


@dataclass(frozen=True)
class TrainSpeedArgs:
    """Training iterations per second of each policy class on one torch thread: each class's model built as
    `fasa train --policy-class CLASS` builds it, on the same demonstrations, running the optimization loop's
    body (a batch of windows, the loss, backward, AdamW, the EMA update) in rounds, the classes taking turns."""

    demos: Path = Path("data/demos")
    """The demonstrations' root (DEMOS/TASK, as `fasa data --root` made it)."""
    task: str = "PickCube-v1"
    batch_size: int = 128
    steps: int = 20
    """Steps per class per round."""
    rounds: int = 6
    out: Path | None = None
    """Also write the JSON here (results/classes/train_speed.json holds the committed one)."""

    def __post_init__(self) -> None:
        at_least_one(batch_size=self.batch_size, steps=self.steps, rounds=self.rounds)


@dataclass(frozen=True)
class RenderCostArgs:
    """What a camera policy's episode pays for its frames: a ManiSkill3 env step with the camera rendered on
    the CPU against the same step with state observations only (the same zero action from the same seed)."""

    task: str = "PickCube-v1"
    image_size: int = 64
    """Camera width and height."""
    steps: int = 100
    """Env steps per observation mode."""
    out: Path = Path("results/classes/render_cost.json")

    def __post_init__(self) -> None:
        from fasa.envs.maniskill import task_spec

        task_spec(self.task)
        at_least_one(image_size=self.image_size, steps=self.steps)


@dataclass(frozen=True)
class ResetCostArgs:
    """What rollout 2 costs per episode: ManiSkill3's reset with the scene rebuilt against a plain reset."""

    task: str = "PickCube-v1"
    repeats: int = 20
    """Resets of each kind (env seeds 1000, 1001, ...)."""
    out: Path = Path("results/reset_cost.json")

    def __post_init__(self) -> None:
        from fasa.envs.maniskill import task_spec

        task_spec(self.task)
        at_least_one(repeats=self.repeats)


SUBCOMMANDS = ("train-speed", "render", "reset", "denoiser-latency", "ray-scaling")
"""`fasa timing-costs`'s measurements, as TimingCostsArgs names them (the CLI checks a name before tyro sees it)."""


@dataclass(frozen=True)
class TimingCostsArgs:
    """Measure what the experiments pay: training speed per policy class, a camera frame's render cost, a rebuilt
    scene's reset cost, a denoiser call of each class, the Ray backend's scaling from 1 to 2 CPUs."""

    measure: tyro.conf.OmitSubcommandPrefixes[
        Annotated[TrainSpeedArgs, tyro.conf.subcommand("train-speed")]
        | Annotated[RenderCostArgs, tyro.conf.subcommand("render")]
        | Annotated[ResetCostArgs, tyro.conf.subcommand("reset")]
        | Annotated[DenoiserLatencyArgs, tyro.conf.subcommand("denoiser-latency")]
        | Annotated[RayScalingArgs, tyro.conf.subcommand("ray-scaling")]
    ]


def train_speed(args: TrainSpeedArgs) -> dict:
    """Median seconds per iteration of each class over the rounds, as it/s and relative to the U-Net."""
    import torch

    from fasa.policies.diffusion_policy import training
    from fasa.policies.diffusion_policy.training_args import POLICY_CLASSES, TrainArgs

    torch.set_num_threads(1)
    runs = {}
    for name in POLICY_CLASSES:
        train_args = TrainArgs(task=args.task, demos=args.demos, policy_class=name, batch_size=args.batch_size)
        demos = training.load_demonstrations(train_args)
        torch.manual_seed(0)
        model, targets = training.build_model(train_args, demos)
        model.train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=train_args.lr, weight_decay=train_args.weight_decay)
        ema = training.EMA(model, train_args.ema_power, train_args.ema_max)
        runs[name] = (model, training.make_batches(model, demos, targets), optimizer, ema)

    def step(name: str, index: int) -> None:
        model, batches, optimizer, ema = runs[name]
        batch = batches.sample(args.batch_size)
        loss = model.compute_loss(batch.obs, batch.actions)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        ema.update(model, index)

    for name in runs:  # warm-up: the first steps pay for allocation, not for the model
        for i in range(3):
            step(name, i)
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.rounds):
        for name in runs:
            start = time.perf_counter()
            for i in range(args.steps):
                step(name, i)
            seconds[name].append((time.perf_counter() - start) / args.steps)
    unet = statistics.median(seconds["unet"])
    return {
        "machine": machine_line(),
        # the machine is shared: its load says how much the figures may be slowed
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "task": args.task,
        "batch_size": args.batch_size,
        "torch_threads": torch.get_num_threads(),
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "classes": {
            name: {
                "params_m": round(sum(p.numel() for p in runs[name][0].parameters()) / 1e6, 3),
                "it_per_s": round(1 / statistics.median(values), 3),
                "seconds_per_it_relative_to_unet": round(statistics.median(values) / unet, 3),
            }
            for name, values in seconds.items()
        },
        "command": f"fasa timing-costs train-speed --demos {args.demos} --task {args.task} "
        f"--batch-size {args.batch_size} --steps {args.steps} --rounds {args.rounds}",
    }


def render_cost(args: RenderCostArgs) -> dict:
    """Median milliseconds per env step with the camera rendered and without, and their ratio."""
    import numpy as np

    from fasa.envs.maniskill import make_env

    envs = {"rgb": make_env(args.task, obs_mode="rgb", image_size=args.image_size), "state": make_env(args.task)}
    seconds: dict[str, list[float]] = {name: [] for name in envs}
    try:
        for env in envs.values():
            env.reset(seed=1000, options={"reconfigure": True})
        action = np.zeros(envs["state"].action_space.shape, dtype=np.float32)
        for _ in range(args.steps):
            for name, env in envs.items():
                start = time.perf_counter()
                env.step(action)
                seconds[name].append(time.perf_counter() - start)
    finally:
        for env in envs.values():
            env.close()
    rgb, state = (1000 * statistics.median(seconds[name]) for name in ("rgb", "state"))
    return {
        "task": args.task,
        "image_size": args.image_size,
        "steps": args.steps,
        "rgb_step_ms": round(rgb, 2),
        "state_step_ms": round(state, 2),
        "ratio": round(rgb / state, 1),
        "machine": machine_line(),
        "command": f"fasa timing-costs render --task {args.task} --image-size {args.image_size} --steps {args.steps}",
    }


def reset_cost(args: ResetCostArgs) -> dict:
    """Median seconds of a plain reset and of one with the scene rebuilt, and their ratio."""
    from fasa.envs.maniskill import make_env, reset_scene

    env = make_env(args.task)
    plain, rebuilt = [], []
    try:
        for i in range(args.repeats):
            start = time.perf_counter()
            env.reset(seed=1000 + i)
            plain.append(time.perf_counter() - start)
            start = time.perf_counter()
            reset_scene(env, 1000 + i)
            rebuilt.append(time.perf_counter() - start)
    finally:
        env.close()
    return {
        "task": args.task,
        "repeats": args.repeats,
        "plain_reset_s": statistics.median(plain),
        "reconfigure_reset_s": statistics.median(rebuilt),
        "ratio": statistics.median(rebuilt) / statistics.median(plain),
        "machine": machine_line(),
        "command": f"fasa timing-costs reset --task {args.task} --repeats {args.repeats}",
    }


def timing_costs(args: TimingCostsArgs) -> dict:
    """Run the chosen measurement, write its JSON (where it has a file) and print it."""
    from fasa.io import write_json_atomic

    measure = args.measure
    run = {
        TrainSpeedArgs: train_speed,
        RenderCostArgs: render_cost,
        ResetCostArgs: reset_cost,
        DenoiserLatencyArgs: denoiser_latency,
        RayScalingArgs: ray_scaling,
    }[type(measure)]
    result = run(measure)
    if measure.out is not None:
        measure.out.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(measure.out, result)
    print(json.dumps(result, indent=2))
    return result
