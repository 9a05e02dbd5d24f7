"""`fasa ship`: copy a trained policy into checkpoints/ with a manifest and its baseline success.

The manifest records how the policy was made (the data and training commands, the
demonstrations, iterations and wall time on the training machine) and its baseline success
rate: success_once over EPISODES episodes with the policy's own sampler and K (the U-Net's 100
DDPM steps, the DiT's 5 DPM-Solver++ steps, flow's 10 Euler steps: what every command runs it at by
default, fasa.policies.loading's rule), on env seeds from 1000 on, which training never used
(demonstrations are planned from seed 0 upward).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from fasa.data.store import DEFAULT_ROOT
from fasa.errors import UsageError
from fasa.io import read_json_object, write_json_atomic

WEIGHTS_FILE, CONFIG_FILE, MANIFEST_FILE = "model.safetensors", "config.json", "manifest.json"

MAX_CHECKPOINT_BYTES = 10 * 1024 * 1024


@dataclass(frozen=True)
class ShipArgs:
    """Evaluate a trained policy's baseline and ship it to checkpoints/TASK (rgb: TASK-rgbSIZE) with a manifest."""

    task: str = "PickCube-v1"
    """The task of `fasa train`, or a suite (MT10): a suite's policy gets a baseline on each of its tasks."""
    obs_mode: str = "state"
    """state, or rgb for a visuomotor policy (as given to `fasa train`)."""
    image_size: int = 64
    """Camera size of an rgb policy."""
    policy_class: str = "unet"
    """unet, dit or flow (as given to `fasa train`): a class other than unet ships as TASK-CLASS."""
    run: Path | None = None
    """Training run folder; default that of `fasa train` with the same task, obs mode and policy class."""
    dest: Path = Path("checkpoints")
    episodes: int = 100
    """Baseline episodes (per task for a suite)."""
    seed: int = 1000
    max_episode_steps: int | None = None
    """Cap on a baseline episode's env steps; default the task's own horizon (see `fasa eval`)."""
    workers: int = 1
    results: Path = Path("results/baseline")
    """Where the baseline evaluation's episodes.jsonl and summary.json are kept."""

    def __post_init__(self) -> None:
        from fasa.envs.registry import SUITES, check_task

        if self.task not in SUITES:
            check_task(self.task)
        if self.obs_mode not in ("state", "rgb"):
            raise UsageError(f"--obs-mode must be state or rgb, got {self.obs_mode!r}")
        if self.image_size < 16:
            raise UsageError(f"--image-size must be >= 16, got {self.image_size}")
        if self.episodes < 1 or self.workers < 1:
            raise UsageError(f"--episodes and --workers must be >= 1, got {self.episodes}, {self.workers}")
        from fasa.train import POLICY_CLASSES

        if self.policy_class not in POLICY_CLASSES:
            raise UsageError(f"--policy-class must be one of {tuple(POLICY_CLASSES)}, got {self.policy_class!r}")


RGB_TRAIN_FLAGS = ("vision_feature_dim", "random_shift", "privileged_weight")
"""TrainArgs of an rgb run that its manifest's train command always repeats (older runs lack some)."""
STATED_TRAIN_FLAGS = (
    "task",
    "obs_mode",
    "image_size",
    "policy_class",
    "iterations",
    "batch_size",
    "threads",
    "demos",
    "out",
)
"""TrainArgs the train command states anyway, or that name this machine's folders."""


def train_flags(train_args: dict, rgb: bool) -> str:
    """The flags that repeat a run's TrainArgs: the rgb ones, and any other that left its default."""
    from dataclasses import fields

    from fasa.policies.diffusion_policy.training_args import DEFAULT_RECIPE, LEGACY_RECIPE, RECIPES
    from fasa.train import TrainArgs

    # a run's recipe sets the switches' defaults; a run from before the option was the first recipe
    recipe = train_args.get("recipe", LEGACY_RECIPE)
    flags = [f" --recipe {recipe}"] if recipe != DEFAULT_RECIPE else []
    for field in fields(TrainArgs):
        key = field.name
        if key == "recipe" or key not in train_args or key in STATED_TRAIN_FLAGS:
            continue
        value, default = train_args[key], RECIPES[recipe].get(key, field.default)
        as_default = list(default) if isinstance(default, tuple) else default
        if (rgb and key in RGB_TRAIN_FLAGS) or value != as_default:
            text = " ".join(str(v) for v in value) if isinstance(value, list) else str(value)
            flags.append(f" --{key.replace('_', '-')} {text}")
    return "".join(flags)


def describe_denoiser(config: dict) -> str:
    """The denoiser and, for a class other than the reference U-Net, its objective."""
    if config.get("denoiser", "unet1d") == "unet1d" and config.get("objective", "ddpm") == "ddpm":
        return "ConditionalUnet1D"
    if config.get("denoiser") == "dit":
        network = (
            f"DiT ({config.get('dit_depth', 4)} blocks, width {config.get('dit_width', 128)}, "
            f"{config.get('dit_heads', 4)} heads; adaLN-Zero + cross-attention to the frames, RMSNorm, QK-norm)"
        )
    else:
        network = "ConditionalUnet1D"
    if config.get("objective", "ddpm") == "flow":
        alpha = config.get("flow_time_alpha", 1.5)
        times = "t uniform" if alpha == 1 else f"t = 0.001 + 0.999 Beta({alpha}, 1) as pi0"
        objective = f"flow matching (velocity noise - actions, {times})"
    else:
        objective = f"DDPM predicting the {'noise' if config.get('prediction_type') == 'epsilon' else 'clean sample'}"
        objective += f", {config.get('beta_schedule')}"
    return f"{network}, {objective}"


def describe_policy(config: dict, training: dict) -> str:
    """One line for the manifest: what the policy sees and how its parts were made."""
    denoiser = describe_denoiser(config)
    if not config.get("image_size"):
        return f"diffusion_policy (state), {denoiser}, EMA weights, fp16 storage"
    side = config["image_size"]
    pooling = (
        f"{config['encoder_keypoints']} spatial-softmax keypoints" if config.get("encoder_keypoints") else "flatten"
    )
    encoder = f"PlainConv encoder ({pooling}, {config['vision_feature_dim']}-d feature)"
    if config.get("state_completion") is not None:
        completion = config["state_completion"]
        return (
            f"diffusion_policy (rgb {side}x{side} + state), {encoder}; a linear head estimates the "
            f"{completion.count(-1)} state dims only the camera shows ({completion.count(-2)} more follow from them) "
            f"for the frozen {denoiser} of {training.get('state_policy')}; EMA weights, fp16 storage"
        )
    return f"diffusion_policy (rgb {side}x{side} + state), {encoder}, {denoiser}, EMA weights, fp16 storage"


def ship(args: ShipArgs) -> Path:
    from fasa.envs.registry import SUITES
    from fasa.eval.evaluate import EvalArgs, evaluate
    from fasa.train import TrainArgs

    trained = TrainArgs(
        task=args.task, obs_mode=args.obs_mode, image_size=args.image_size, policy_class=args.policy_class
    )
    run = Path(args.run) if args.run is not None else trained.run_dir
    rgb = args.obs_mode == "rgb"
    name = trained.name
    mode_flags = f" --obs-mode rgb --image-size {args.image_size}" if rgb else ""
    class_flag = f" --policy-class {args.policy_class}" if args.policy_class != "unet" else ""
    exported = run / "policy"
    if not (exported / WEIGHTS_FILE).is_file():
        hint = "check --run" if args.run is not None else f"run `fasa train --task {args.task}` first, or pass --run"
        raise UsageError(f"no trained policy at {exported} ({hint})")
    meta = read_json_object(exported / CONFIG_FILE)
    training = meta.get("training", {})
    if training.get("task") != args.task:
        raise UsageError(f"{exported} was trained on {training.get('task')!r}, not {args.task!r}")
    if training.get("obs_mode", "state") != args.obs_mode:
        raise UsageError(f"{exported} is a {training.get('obs_mode', 'state')} policy, not {args.obs_mode}")
    if training.get("policy_class", "unet") != args.policy_class:
        raise UsageError(
            f"{exported} is a {training.get('policy_class', 'unet')} policy, not {args.policy_class} "
            "(pass its own --policy-class)"
        )
    from fasa.policies.loading import resolve

    own = resolve(exported, "fasa", command="fasa ship")  # the rule every command defaults to: its own
    sampler, steps = own.sampler, own.base_steps
    size = (exported / WEIGHTS_FILE).stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        raise UsageError(f"{exported / WEIGHTS_FILE} is {size / 2**20:.1f} MiB; shipped checkpoints stay under 10 MiB")

    target = Path(args.dest) / name
    target.mkdir(parents=True, exist_ok=True)
    for file in (WEIGHTS_FILE, CONFIG_FILE):
        shutil.copyfile(exported / file, target / file)

    out = Path(args.results) / f"{name}-{sampler}-{steps}"
    tasks = SUITES.get(args.task)
    baselines = {}
    for task in tasks or (args.task,):
        task_out = out / task if tasks else out
        summary = evaluate(
            EvalArgs(
                task=task,
                modes=("baseline",),
                episodes=args.episodes,
                seed=args.seed,
                sampler=sampler,
                base_steps=steps,
                policy=target,
                out=task_out,
                workers=args.workers,
                max_episode_steps=args.max_episode_steps,
            )
        )
        baselines[task] = (summary["modes"]["baseline"], task_out)
    eval_task = "TASK" if tasks else args.task
    eval_out = out / "TASK" if tasks else out
    cap = f" --max-episode-steps {args.max_episode_steps}" if args.max_episode_steps is not None else ""
    eval_command = (
        f"fasa eval --task {eval_task} --modes baseline --episodes {args.episodes} --seed {args.seed} "
        f"--sampler {sampler} --base-steps {steps}{cap} --policy {target} --out {eval_out}"
    ) + (f"  (TASK: each of {', '.join(tasks)})" if tasks else "")
    train_args = read_json_object(run / "args.json")
    loss_log = _keep_training_log(run, Path(args.results) / f"{name}-train")
    demo_meta = training.get("demo_meta", {})
    planning = demo_meta.get("planning", demo_meta)  # an rgb set keeps its state set's planning record
    if tasks:
        data_command = f"fasa data --suite {args.task} --num-demos {_suite_demos_per_task(demo_meta)}"
    else:
        num_demos = planning.get("request", {}).get("num_demos", 100)
        data_command = f"fasa data --tasks {args.task} --num-demos {num_demos}{mode_flags}"
    demos = Path(train_args.get("demos", DEFAULT_ROOT))
    demos_flag = f" --demos {demos}" if demos != DEFAULT_ROOT else ""  # a set made elsewhere than fasa data's default
    if demos_flag:
        data_command += f" --root {demos}"

    def measured(result: dict, folder: Path) -> dict:
        return {
            "episodes": result["episodes"],
            "success_once": result["success_rate"],
            "success_ci95": result["success_ci95"],
            "results": str(folder / "summary.json"),
        }

    baseline: dict = {
        "sampler": sampler,
        "steps": steps,
        "episodes": args.episodes,
        "env_seeds": [args.seed, args.seed + args.episodes - 1],
    }
    if args.max_episode_steps is not None:
        baseline["max_episode_steps"] = args.max_episode_steps
    if tasks:
        per_task = {task: measured(*baselines[task]) for task in tasks}
        baseline["success_once"] = sum(r["success_once"] for r in per_task.values()) / len(per_task)
        baseline["per_task"] = per_task
    else:
        baseline |= measured(*baselines[args.task])
    manifest = {
        "task": args.task,
        "name": name,
        "policy": describe_policy(meta["config"], training),
        "commands": {
            "data": data_command,
            "train": (
                f"fasa train --task {args.task}{mode_flags}{class_flag} --iterations {train_args['iterations']} "
                f"--batch-size {train_args['batch_size']} --threads {train_args.get('threads') or 'None'}{demos_flag}"
                + train_flags(train_args, rgb)
            ),
            "ship": (
                f"fasa ship --task {args.task}{mode_flags}{class_flag} --episodes {args.episodes} --seed {args.seed}"
                + cap
            ),
            "baseline_eval": eval_command,
        },
        "demonstrations": training.get("demonstrations"),
        "demonstration_source": _suite_sources(demo_meta)
        if tasks
        else {
            "planning_failures": planning.get("planning_failures"),
            "last_seed": planning.get("last_seed"),
            "conversion_failures": demo_meta.get("conversion_failures"),
            "converted": demo_meta.get("converted"),
            # what the demonstrations cost (`fasa data`, planning and conversion), beside what they gave
            "wall_time_s": demo_meta.get("wall_time_s"),
        },
        "iterations": training.get("iterations"),
        "batch_size": training.get("batch_size"),
        "train_wall_time_min": round(training.get("train_seconds", 0) / 60, 1),
        "train_machine": "2-core x86-64 CPU, no GPU",
        "weights_bytes": size,
        **({"training_log": loss_log} if loss_log else {}),
        "baseline": baseline,
    }
    write_json_atomic(target / MANIFEST_FILE, manifest)
    scope = f" per task, mean over {len(tasks)} tasks" if tasks else ""
    rate = 100 * baseline["success_once"]
    print(f"shipped {target}: baseline success {rate:.1f}% over {args.episodes} episodes{scope}")
    return target


TRAINING_FILES = ("args.json", "train_log.jsonl")
"""What a run folder keeps of its training (the rest, optimizer state and exports, stays in runs/)."""


def _keep_training_log(run: Path, folder: Path) -> str | None:
    """Copy the run's arguments and loss log beside the baseline's results, so the loss curve ships too."""
    if not (run / "train_log.jsonl").is_file():
        return None  # a run made before fasa train wrote one
    folder.mkdir(parents=True, exist_ok=True)
    for file in TRAINING_FILES:
        if (run / file).is_file():
            shutil.copyfile(run / file, folder / file)
    return str(folder / "train_log.jsonl")


def _suite_demos_per_task(demo_meta: dict) -> int:
    """The --num-demos a suite's demonstrations were made with (its tasks' largest request)."""
    requests = [m.get("request", {}).get("num_demos", 0) for m in demo_meta.get("tasks", {}).values()]
    return max(requests, default=0)


def _suite_sources(demo_meta: dict) -> dict:
    """Per task of a suite: how its scripted expert's demonstrations were made (kept, tried, failures)."""
    return {
        task: {
            "converted": m.get("converted"),
            "attempted": m.get("attempted"),
            "expert_failures": m.get("expert_failures"),
            "expert_success_rate": m.get("expert_success_rate"),
            "wall_time_s": m.get("wall_time_s"),
        }
        for task, m in demo_meta.get("tasks", {}).items()
    }
