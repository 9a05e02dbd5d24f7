"""`fasa distill`: consistency distillation of a trained Diffusion Policy into a one- or two-call student.

The method (Song et al.'s consistency distillation, as Consistency Policy and LCM apply it to a trained
diffusion model): the teacher's probability-flow ODE is cut into a grid of N + 1 points, from the clean end
(``t_0``) to pure noise (``t_N``), where one step of the teacher's own deterministic solver joins two
neighbours: DDIM for a diffusion teacher (epsilon or sample prediction), Euler for a flow-matching one. Each
iteration noises a demonstration chunk to a random grid point ``t_{n+1}``, lets the frozen teacher take one
solver step to ``t_n``, and trains the student's consistency function ``f`` to give at ``t_{n+1}`` what an EMA
copy of itself (the target network) gives at ``t_n``: ``|| f_theta(x_{n+1}, t_{n+1}) - f_target(x_n, t_n) ||^2``.
The boundary condition ``f(x, t_0) = x`` anchors the chain at the data end, so the student learns to jump from
any point of the ODE to its end, and from pure noise in one call.

The parametrization, ``f(x, t) = c_skip(t) * x + c_out(t) * F(x, t)`` with ``F`` the network, is chosen so that
``f`` is exactly what an existing sampler's last step computes from the network's output, which is why the
student needs no new sampler, objective or file format:

* A diffusion teacher's student predicts the clean sample (``prediction_type="sample"``, the DiT's objective) on
  the teacher's noise schedule, and its sampler is DPM-Solver++ (``dpm``). ``t_0`` is the schedule's clean end,
  where ``alpha_bar = 1`` (the level DDIM and DPM-Solver++ finish at, never a network input), with
  ``c_skip = 1, c_out = 0``; at every network timestep ``c_skip = 0, c_out = 1``: ``f`` is the predicted sample.
  The grid's other points are the timesteps of DPM-Solver++'s trailing schedule at N steps (``k - 1, 2k - 1,
  ..., T - 1`` with ``k = T / N``), so 1 call is the network at ``T - 1`` on pure noise, whose prediction
  DPM-Solver++ returns as it is, and 2 calls (an even N) add the DDIM jump to ``T / 2 - 1`` along the noise the
  first prediction implies and a second prediction there. (DDIM's own "leading" spacing puts a 1-call run at
  timestep 0, so the student's sampler is DPM-Solver++, which at one or two calls takes exactly these steps.)
* A flow teacher's student stays a flow policy (velocity, Euler): ``f(x, t) = x - t * F(x, t)``, i.e.
  ``c_skip = 1, c_out = -t``, which is the identity at ``t_0 = 0`` and Euler's jump from ``t`` straight to 0, so
  one Euler call at ``t = 1`` returns ``f`` of the noise, and two calls (``t = 1, 0.5``) re-noise along the
  straight path before the second jump.

In both, the grid's noisy end is where the samplers start: a diffusion schedule's last timestep (alpha_bar
about 0, so the chunk noised there is the sampler's pure noise) and flow time 1. The loss weighs the grid's
points alike (a squared error, as the policies' own losses).

The student starts from the teacher's weights (an epsilon teacher's network then predicts noise where a sample
is wanted; the loss moves it from the clean end up) and is exported, its online weights rather than the
target's, with the teacher's config but for the prediction, the sampler and K (1 or 2): an ordinary checkpoint
that `DiffusionPolicy.load`, the engines and their ONNX export, `fasa serve`, `fasa eval` (at its own sampler
and K, or ``--base-steps 2``) and `fasa tune` take as they take the teacher. Its manifest names the teacher by
weights hash.

Resumable as `fasa train` is: ``OUT/state.safetensors`` (safetensors with a JSON header, no pickle) holds the
student, the target network, the optimizer moments, the RNG states and the step, replaced atomically every
``checkpoint_every`` steps, so a killed run started again continues from its last save and ends with the
weights of an uninterrupted run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import torch
import torch.nn.functional as F

from fasa.errors import UsageError
from fasa.io import append_json_line, write_json_atomic
from fasa.policies.checkpoint import MANIFEST_FILE, WEIGHTS_FILE
from fasa.policies.diffusion_policy.configuration import DiffusionPolicyConfig
from fasa.policies.diffusion_policy.distill_args import LOG_FILE, RESUME_MAY_CHANGE, STATE_FILE, DistillArgs
from fasa.policies.diffusion_policy.modeling import DiffusionPolicy
from fasa.policies.diffusion_policy.objective import FlowMatchingObjective
from fasa.sampling import Denoiser

if TYPE_CHECKING:
    from fasa.data.windows import Batch, WindowBatches
    from fasa.policies.diffusion_policy.training import Demonstrations

STUDENT_SAMPLERS = {"ddpm": "dpm", "flow": "euler"}
"""The sampler a student of each teacher objective is stored with (see the module's docstring)."""


# -- the teacher's ODE and the student's consistency function -------------------------------------
class Trajectory(Protocol):
    """The grid of the teacher's ODE: grid index 0 is the clean end, ``ode_steps`` pure noise."""

    ode_steps: int

    def noised(self, actions: torch.Tensor, noise: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """The chunks noised to grid points ``index`` (B,), each >= 1."""
        ...

    def teacher_step(
        self, teacher: Denoiser, sample: torch.Tensor, index: torch.Tensor, condition: torch.Tensor
    ) -> torch.Tensor:
        """One step of the teacher's solver from grid points ``index`` (>= 1) to ``index - 1``."""
        ...

    def scalings(self, index: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``c_skip`` and ``c_out`` at grid points ``index``, shaped to broadcast over ``like``."""
        ...

    def consistency(
        self, denoiser: Denoiser, sample: torch.Tensor, index: torch.Tensor, condition: torch.Tensor
    ) -> torch.Tensor:
        """``f(x, t) = c_skip(t) x + c_out(t) F(x, t)`` at grid points ``index``: ``x`` itself at index 0."""
        ...


def _per_sample(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return values.reshape(-1, *([1] * (like.ndim - 1))).to(like.dtype)


class DiffusionTrajectory:
    """A DDPM teacher's ODE on the grid of DPM-Solver++'s trailing N-step schedule, stepped by DDIM.

    Grid point n >= 1 is timestep ``n * k - 1`` (``k = num_train_timesteps / N``); point 0 is the clean end,
    alpha_bar = 1, where DDIM's last step lands (timestep -1 here, never given to a network).
    """

    def __init__(self, config: DiffusionPolicyConfig, ode_steps: int) -> None:
        from fasa.policies.diffusion_policy.objective import DDPMObjective
        from fasa.sampling.ddim import DDIM

        total = config.num_train_timesteps
        if total % ode_steps:
            raise UsageError(
                f"DistillArgs.ode_steps must divide the teacher's num_train_timesteps ({total}), got {ode_steps}"
            )
        self.ode_steps, self.stride = ode_steps, total // ode_steps
        # the teacher's own DDIM (its prediction type and clipping), whose step to "timestep - stride" is one grid
        # step when called as a run of N steps
        self.ddim = DDIM(DDPMObjective(config).scheduler("ddim").config)
        self.alphas_cumprod = self.ddim.alphas_cumprod

    def timesteps(self, index: torch.Tensor) -> torch.Tensor:
        """The timesteps of grid points ``index``: -1 (the clean end) for index 0."""
        return index.long() * self.stride - 1

    def noised(self, actions: torch.Tensor, noise: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        alpha = _per_sample(self.alphas_cumprod[self.timesteps(index)], actions)
        return alpha.sqrt() * actions + (1 - alpha).sqrt() * noise

    def teacher_step(
        self, teacher: Denoiser, sample: torch.Tensor, index: torch.Tensor, condition: torch.Tensor
    ) -> torch.Tensor:
        timesteps = self.timesteps(index)
        output = teacher(sample, timesteps, condition)
        return self.ddim.step(output, timesteps, sample, self.ode_steps).prev_sample

    def scalings(self, index: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c_skip = _per_sample((index == 0).float(), like)
        return c_skip, 1 - c_skip

    def consistency(
        self, denoiser: Denoiser, sample: torch.Tensor, index: torch.Tensor, condition: torch.Tensor
    ) -> torch.Tensor:
        c_skip, c_out = self.scalings(index, sample)
        # the network's timestep at the clean end is a placeholder: c_out = 0 there
        prediction = denoiser(sample, self.timesteps(index).clamp(min=0), condition)
        return c_skip * sample + c_out * prediction


class FlowTrajectory:
    """A flow teacher's ODE on N + 1 equally spaced times ``t = n / N``, stepped by Euler (t = 0: the clean end)."""

    def __init__(self, ode_steps: int) -> None:
        self.ode_steps = ode_steps

    def times(self, index: torch.Tensor) -> torch.Tensor:
        return index.float() / self.ode_steps

    def noised(self, actions: torch.Tensor, noise: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return FlowMatchingObjective.interpolate(actions, noise, self.times(index))

    def teacher_step(
        self, teacher: Denoiser, sample: torch.Tensor, index: torch.Tensor, condition: torch.Tensor
    ) -> torch.Tensor:
        velocity = FlowMatchingObjective.velocity(teacher)(sample, self.times(index), condition)
        return sample - velocity / self.ode_steps

    def scalings(self, index: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        time = _per_sample(self.times(index), like)
        return torch.ones_like(time), -time

    def consistency(
        self, denoiser: Denoiser, sample: torch.Tensor, index: torch.Tensor, condition: torch.Tensor
    ) -> torch.Tensor:
        c_skip, c_out = self.scalings(index, sample)
        return c_skip * sample + c_out * FlowMatchingObjective.velocity(denoiser)(sample, self.times(index), condition)


def trajectory_for(config: DiffusionPolicyConfig, ode_steps: int) -> Trajectory:
    """The teacher's ODE grid for its objective."""
    if config.objective == "ddpm":
        return DiffusionTrajectory(config, ode_steps)
    if config.objective == "flow":
        return FlowTrajectory(ode_steps)
    raise UsageError(f"fasa distill takes a ddpm or flow teacher, got objective {config.objective!r}")


# -- the networks -----------------------------------------------------------------------------------
def load_teacher(folder: Path) -> DiffusionPolicy:
    """The teacher, frozen; a one-line UsageError for a folder that is no fasa policy or one this cannot distill."""
    teacher = DiffusionPolicy.load(folder)
    if teacher.config.state_completion is not None:
        raise UsageError(
            f"DistillArgs.teacher: {folder} samples with a frozen state policy's denoiser; distill that state "
            f"policy ({teacher.extra.get('training', {}).get('state_policy')}) instead"
        )
    if teacher.config.objective not in STUDENT_SAMPLERS:
        raise UsageError(f"DistillArgs.teacher: {folder} has objective {teacher.config.objective!r}; need ddpm or flow")
    teacher.requires_grad_(False)
    return teacher.eval()


def student_config(teacher: DiffusionPolicyConfig, calls: int) -> DiffusionPolicyConfig:
    """The teacher's config, predicting the clean sample (a diffusion teacher) with its 1- or 2-call sampler."""
    data = teacher.to_dict()
    if teacher.objective == "ddpm":
        data["prediction_type"] = "sample"
    data["sampler"] = STUDENT_SAMPLERS[teacher.objective]
    data["num_inference_steps"] = calls
    return DiffusionPolicyConfig.from_dict(data)


def build_student(teacher: DiffusionPolicy, calls: int) -> DiffusionPolicy:
    """The student: the teacher's architecture and weights (normalizers included) with the student's config."""
    student = DiffusionPolicy(student_config(teacher.config, calls))
    student.load_state_dict(teacher.state_dict())
    student.requires_grad_(True)
    return student


class TargetNetwork:
    """The target network: an EMA of the student at a fixed decay, which gives the consistency target.

    ``shadow`` is its state, as :func:`fasa.policies.diffusion_policy.training.save_training_state` saves an EMA.
    """

    def __init__(self, student: DiffusionPolicy, decay: float) -> None:
        self.module = DiffusionPolicy(student.config)
        self.module.load_state_dict(student.state_dict())
        self.module.requires_grad_(False)
        self.module.eval()
        self.decay = decay

    @property
    def shadow(self) -> dict[str, torch.Tensor]:
        return self.module.state_dict()

    @shadow.setter
    def shadow(self, state: dict[str, torch.Tensor]) -> None:
        self.module.load_state_dict(state)

    @torch.no_grad()
    def update(self, student: DiffusionPolicy) -> None:
        target = self.module.state_dict()
        for key, value in student.state_dict().items():
            if value.is_floating_point():
                target[key].mul_(self.decay).add_(value.detach(), alpha=1 - self.decay)
            else:
                target[key].copy_(value)


def consistency_loss(
    student: DiffusionPolicy,
    target: DiffusionPolicy,
    teacher: DiffusionPolicy,
    trajectory: Trajectory,
    batch: Batch,
) -> torch.Tensor:
    """The consistency-distillation loss on a batch of windows (see the module's docstring)."""
    actions = batch.actions
    if teacher.action_normalizer is not None:
        actions = teacher.action_normalizer(actions)
    # the noise is drawn before the grid points, as the objectives draw it before their timesteps
    noise = torch.randn_like(actions)
    index = torch.randint(1, trajectory.ode_steps + 1, (actions.shape[0],))
    noisy = trajectory.noised(actions, noise, index)
    with torch.no_grad():
        stepped = trajectory.teacher_step(
            teacher.denoiser, noisy, index, teacher.condition(batch.obs, batch.frames).condition
        )
        goal = trajectory.consistency(
            target.denoiser, stepped, index - 1, target.condition(batch.obs, batch.frames).condition
        )
    condition = student.condition(batch.obs, batch.frames).condition
    return F.mse_loss(trajectory.consistency(student.denoiser, noisy, index, condition), goal)


# -- the data ---------------------------------------------------------------------------------------
def teacher_demonstrations(args: DistillArgs, teacher: DiffusionPolicy) -> Demonstrations:
    """The first ``num_demos`` of the teacher's demonstrations (default: all it was trained on), refused where
    the folder holds other ones than it was trained on."""
    from fasa.policies.diffusion_policy.training import load_demonstrations
    from fasa.policies.diffusion_policy.training_args import TrainArgs

    training = teacher.extra.get("training", {})
    task, count = training.get("task"), args.num_demos or training.get("demonstrations")
    if task is None or count is None:
        raise UsageError(
            f"DistillArgs.teacher: {args.teacher}/config.json has no training record (task, demonstrations)"
        )
    config = teacher.config
    obs_mode = "rgb" if config.uses_images else "state"
    read = TrainArgs(
        task=task,
        demos=args.demos_root(),
        num_demos=count,
        obs_mode=obs_mode,
        image_size=config.image_size or 64,
        privileged_weight=0.0,
    )
    demos = load_demonstrations(read)
    problem = _other_demonstrations(training.get("demo_meta", {}), demos.meta, count)
    if problem:
        raise UsageError(
            f"DistillArgs.demos: {read.demo_folder} holds other demonstrations than the teacher's ({problem})"
        )
    return demos


def _other_demonstrations(trained: dict, found: dict, count: int) -> str | None:
    """What differs between the teacher's demonstration record and a folder's meta (None: the same first
    ``count``): the planner's request (but for its count) and the seeds of the first ``count`` episodes."""
    if "tasks" in trained and "tasks" in found:  # a suite: each task's set
        for task, meta in trained["tasks"].items():
            problem = _other_demonstrations(meta, found["tasks"].get(task, {}), count)
            if problem:
                return f"{task}: {problem}"
        return None
    trained, found = trained.get("planning", trained), found.get("planning", found)
    for key in ("env_id", "start_seed", "obs_mode"):
        if key in trained.get("request", {}) and trained["request"][key] != found.get("request", {}).get(key):
            return f"request {key} {found.get('request', {}).get(key)!r}, the teacher's {trained['request'][key]!r}"
    seeds, own = found.get("planned_seeds"), trained.get("planned_seeds")
    if own is not None and (seeds is None or seeds[:count] != own[:count]):
        return f"the first {count} planner seeds differ"
    return None


def make_windows(teacher: DiffusionPolicy, demos: Demonstrations) -> WindowBatches:
    from fasa.policies.diffusion_policy.training import make_batches

    return make_batches(teacher, demos, None)


# -- the run ----------------------------------------------------------------------------------------
def distill(args: DistillArgs, stop_after: int | None = None) -> Path | None:
    """Distill (or resume) and export the student; returns its folder, or None where ``stop_after`` (a step
    count) ended the run early, its state saved for a later call to resume."""
    from fasa.schedule_file import folder_sha256

    if args.threads:
        torch.set_num_threads(args.threads)
    run = args.run_dir
    teacher_sha = folder_sha256(args.teacher)
    teacher = load_teacher(args.teacher)
    trajectory = trajectory_for(teacher.config, args.ode_steps)
    if (run / STATE_FILE).exists():
        _check_resumable(run, args)
    demos = teacher_demonstrations(args, teacher)  # missing demonstrations fail before a run folder exists
    run.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)  # the student's copy, then the batches and the noise
    student = build_student(teacher, args.calls)
    windows = make_windows(teacher, demos)
    record = teacher.extra.get("training", {})
    recipe = record.get("recipe", {})
    settings = {
        "batch_size": args.batch_size or record.get("batch_size") or 64,
        "grad_clip": args.grad_clip if args.grad_clip is not None else recipe.get("grad_clip", 0.0),
        "adam_betas": tuple(recipe.get("adam_betas", (0.9, 0.999))),
    }
    seconds = optimize(student, teacher, trajectory, windows, args, settings, teacher_sha, stop_after)
    if seconds is None:
        return None
    export = export_student(student, teacher, args, settings, teacher_sha, demos, len(windows), seconds)
    print(f"exported the consistency student to {export} ({seconds / 60:.1f} min of distillation)")
    return export


def _check_resumable(run: Path, args: DistillArgs) -> None:
    """Refuse to resume a run folder started with other settings (its state would not continue this run)."""
    stored_path = run / "args.json"
    if not stored_path.exists():
        return
    stored = json.loads(stored_path.read_text())
    changed = [
        f"{key} {stored.get(key)!r} -> {value!r}"
        for key, value in args.to_json().items()
        if key not in RESUME_MAY_CHANGE and stored.get(key) != value
    ]
    if changed:
        raise UsageError(
            f"{run} holds a distillation started with other settings ({'; '.join(changed)}); "
            "resume it with its own settings or distill into a new --out"
        )


@dataclass
class _Clock:
    before: float
    started: float

    def seconds(self) -> float:
        return self.before + time.time() - self.started


def optimize(
    student: DiffusionPolicy,
    teacher: DiffusionPolicy,
    trajectory: Trajectory,
    windows: WindowBatches,
    args: DistillArgs,
    settings: dict,
    teacher_sha: str,
    stop_after: int | None = None,
) -> float | None:
    """Train the student to ``args.iterations`` steps, resuming from the run's state where it exists; returns
    the seconds distilled in all sessions of the run, or None where ``stop_after`` left the loop first (its state
    saved, as a kill right after a save would leave it)."""
    from diffusers.optimization import get_cosine_schedule_with_warmup

    from fasa.policies.diffusion_policy.training import keep_log_until, load_training_state, save_training_state
    from fasa.progress import progress

    run = args.run_dir
    state_path, log_path = run / STATE_FILE, run / LOG_FILE
    parameters = [parameter for parameter in student.parameters() if parameter.requires_grad]
    optimizer = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=args.weight_decay, betas=settings["adam_betas"])
    target = TargetNetwork(student, args.target_decay)
    step, before = 0, 0.0
    if state_path.exists():
        step, meta = load_training_state(state_path, student, target, optimizer)
        if meta.get("teacher_sha256") != teacher_sha:
            raise UsageError(f"DistillArgs.teacher: {args.teacher}'s weights are not those {run} was distilled from")
        before = float(meta.get("train_seconds", 0.0))
        print(f"resuming {run} at step {step}/{args.iterations}")
    schedule = get_cosine_schedule_with_warmup(optimizer, args.warmup, args.iterations, last_epoch=step - 1)
    write_json_atomic(run / "args.json", args.to_json())
    keep_log_until(log_path, step)
    last = args.iterations if stop_after is None else min(stop_after, args.iterations)
    clock = _Clock(before, time.time())
    student.train()
    with (
        log_path.open("a") as log,
        progress(total=args.iterations, initial=step, desc=f"distill {args.teacher.name}", unit="it") as bar,
    ):
        while step < last:
            batch = windows.sample(settings["batch_size"])
            loss = consistency_loss(student, target.module, teacher, trajectory, batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if settings["grad_clip"] > 0:
                torch.nn.utils.clip_grad_norm_(parameters, settings["grad_clip"])
            optimizer.step()
            schedule.step()
            target.update(student)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % args.log_every == 0 or step == last:
                entry = {"step": step, "loss": round(loss.item(), 6), "lr": schedule.get_last_lr()[0]}
                append_json_line(log, entry | {"seconds": round(clock.seconds(), 1)})
            if step % args.checkpoint_every == 0 or step == last:
                meta = {"train_seconds": clock.seconds(), "teacher_sha256": teacher_sha}
                save_training_state(state_path, student, target, optimizer, step, meta)
    student.eval()
    return clock.seconds() if last == args.iterations else None


# -- export -----------------------------------------------------------------------------------------
def export_student(
    student: DiffusionPolicy,
    teacher: DiffusionPolicy,
    args: DistillArgs,
    settings: dict,
    teacher_sha: str,
    demos: Demonstrations,
    windows: int,
    seconds: float,
) -> Path:
    """Save the student as ``RUN/policy`` (config.json, model.safetensors, manifest.json)."""
    export = args.run_dir / "policy"
    config = student.config
    objective = "ddim" if teacher.config.objective == "ddpm" else "euler"
    distillation = {
        "method": "consistency distillation",
        "teacher": str(args.teacher),
        "teacher_sha256": teacher_sha,
        "teacher_ode": objective,
        "ode_steps": args.ode_steps,
        "target_decay": args.target_decay,
        "iterations": args.iterations,
        "batch_size": settings["batch_size"],
        "lr": args.lr,
        "warmup": args.warmup,
        "grad_clip": settings["grad_clip"],
        "demonstrations": len(demos.observations),
        "windows": windows,
        "train_seconds": round(seconds, 1),
        "torch_threads": torch.get_num_threads(),
    }
    extra = {k: v for k, v in teacher.extra.items() if k in ("fasa_stats", "training")}
    student.save(export, extra=extra | {"distillation": distillation})
    teacher_manifest = _read_manifest(args.teacher)
    prediction = "the clean sample" if config.objective == "ddpm" else "the velocity"
    manifest = {
        "task": teacher.extra.get("training", {}).get("task"),
        "name": args.run_dir.name,
        "policy": (
            f"diffusion_policy consistency student of {args.teacher} ({config.denoiser} predicting {prediction}), "
            f"{config.sampler} at {config.num_inference_steps} call(s), fp16 storage"
        ),
        "teacher": {
            "path": str(args.teacher),
            "name": teacher_manifest.get("name", args.teacher.name),
            "weights_sha256": teacher_sha,
        },
        "commands": {"distill": args.command()},
        "sampler": config.sampler,
        "steps": config.num_inference_steps,
        "demonstrations": len(demos.observations),
        "iterations": args.iterations,
        "batch_size": settings["batch_size"],
        "distill_wall_time_s": round(seconds, 1),
        "distill_wall_time_min": round(seconds / 60, 1),
        "torch_threads": torch.get_num_threads(),
        "weights_bytes": (export / WEIGHTS_FILE).stat().st_size,
        "distill_log": str(args.run_dir / LOG_FILE),
    }
    write_json_atomic(export / MANIFEST_FILE, manifest)
    return export


def _read_manifest(folder: Path) -> dict:
    path = Path(folder) / MANIFEST_FILE
    try:
        data = json.loads(path.read_text()) if path.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def main(args: DistillArgs) -> None:
    distill(args)


__all__ = [
    "DiffusionTrajectory",
    "DistillArgs",
    "FlowTrajectory",
    "TargetNetwork",
    "build_student",
    "consistency_loss",
    "distill",
    "load_teacher",
    "main",
    "student_config",
    "trajectory_for",
]
