"""`fasa calibrate` itself: its arguments, and the command that replays, measures, recommends and writes
calibration.json and calibration.png (the package's docstring says what is measured and why)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fasa.data.store import DEFAULT_ROOT
from fasa.errors import UsageError
from fasa.eval.calibrate.measure import RecordedEpisode, executed_actions, load_recorded, measure
from fasa.eval.calibrate.recommend import SAFE_TOLERANCE, _keep_k, _quantiles, candidate_table, recommend, safe_end
from fasa.eval.calibrate.report import format_table, plot_calibration
from fasa.modes import parse_mode
from fasa.policies.formats import policy_format
from fasa.policies.loading import resolve
from fasa.runtime import policy_option

DEFAULT_ADAPTIVE = {"fasa-plus": 1, "fasa-plus[min=3]": 3, "fasa-plus[min=4]": 4}
"""The adaptive candidates measured by default, with their floors (one is left out where its floor is not below K)."""


EVERY_N_UP_TO = 32
"""The default candidates hold every static N up to this (and below K); above it, the eighths of K."""


def default_candidates(base_steps: int) -> tuple[str, ...]:
    """Every static N below K up to EVERY_N_UP_TO (a strong policy's fastest kept N can lie anywhere up to K - 1, so
    a fixed grid could leave the safe end out of reach), above it N = K/8, 2K/8, ..., 7K/8 (the replay's cost grows
    with the sum of the candidates' N: a DDPM K = 100 stays a few times K = 16's), and fasa-plus with the floors
    below K."""
    statics = set(range(1, min(base_steps, EVERY_N_UP_TO + 1)))
    statics |= {round(base_steps * i / 8) for i in range(1, 8) if base_steps > EVERY_N_UP_TO}
    names = tuple(f"static-{n}" for n in sorted(statics) if 0 < n < base_steps)
    return names + tuple(name for name, floor in DEFAULT_ADAPTIVE.items() if floor < base_steps)


DEFAULT_DEMOS_ROOT = DEFAULT_ROOT  # the name calibrate exported before the store held it
CALIBRATION_FILE = "calibration.json"
PLOT_FILE = "calibration.png"
EVAL_SEEDS_START = 1000
"""`fasa eval`'s first env seed: recorded episodes on seeds from here on are left out, so that a
calibration never looks at the episodes an evaluation later scores."""
RECOMMENDATION_NOTE = (
    "the safe end of the range: offline deviations do not predict success well enough to recommend the fast "
    "end (results/calibrate/validation.json); `fasa tune` measures the fastest schedule that keeps success"
)
FORCE_NOTE = (
    "adaptive candidates are evaluated force-free: recorded episodes carry no contact forces, so the "
    "controller sees the policy's qpos, qvel and visual feature with force=None (its range follows "
    "the visual change alone)"
)
DEVIATION_NOTE = (
    "mean absolute difference between a candidate's executed chunk (the first act_horizon actions) and "
    "the K-step chunk of the same observation and noise, in the policy's action units"
)
SPREAD_NOTE = (
    "mean absolute difference between two K-step chunks of the same observation with different noise: "
    "the policy's own sampling variability"
)


@dataclass(frozen=True)
class CalibrateArgs:
    """Measure, without a simulator, how far each candidate step schedule's action chunks deviate from
    the full-K chunks on recorded observations, and recommend the cheapest schedule within tolerance.

    Writes calibration.json (per-candidate deviations and the recommendation) and calibration.png.
    """

    task: str | None = None
    """ManiSkill3 env id: sets the defaults of --policy (the shipped checkpoints/TASK), --demos and --out;
    default the task the --demos folder records, else PickCube-v1."""
    policy: Path | None = None
    """Policy checkpoint folder; default the shipped checkpoints/TASK. With --policy-format python: MODULE:FACTORY or
    path/to/file.py:FACTORY."""
    policy_format: str = "fasa"
    """fasa: a checkpoint of this project. python: your own FASAPolicy made by FACTORY() (no arguments), replayed on its
    own sampler and K unless it has use_sampler (--sampler then defaults to its own)."""
    demos: Path | None = None
    """Recorded episodes: a folder made by `fasa data` (meta.json and the converted .h5/.json), or
    episodes recorded in the same format; default data/demos/TASK."""
    sampler: str = "ddim"
    """ddpm, ddim or dpm (DPM-Solver++); euler for a flow policy. Default ddim, this command's own (`fasa eval` and
    `fasa serve` take the policy's own sampler where none is given: pass --sampler euler for a flow policy, dpm for
    the DiT); a --policy-format python policy without use_sampler: its own."""
    base_steps: int | None = None
    """K, the reference's steps; default as `fasa eval` (fasa.policies.loading's one rule): the policy's own K
    with its own sampler, else 100 for ddpm and 16 for the others."""
    candidates: tuple[str, ...] | None = None
    """Schedules to measure, named as `fasa eval --modes`: static-N, or an adaptive mode (fasa,
    fasa-plus, fasa-plus[min=3], ...). Default every static N below K (above 32: the eighths of K), and fasa-plus
    (plain and with floors 3 and 4, where below K)."""
    episodes: int = 20
    """Recorded episodes to replay (the first ones; fewer when the folder holds fewer)."""
    tolerance: float = 0.5
    """A candidate qualifies when its mean deviation is at most TOLERANCE x noise_spread."""
    out: Path | None = None
    """Result folder; default runs/calibrate/TASK-SAMPLER-K."""
    threads: int = 1
    """torch CPU threads."""
    engine: str = "auto"
    """What computes the denoiser calls: eager, traced, onnxruntime, openvino or auto, the fastest this machine has
    for the policy (fasa.sampling.engines)."""
    device: str = "cpu"
    """cpu, or cuda (a one-line error without a GPU)."""

    def __post_init__(self) -> None:
        from fasa.envs.maniskill import task_spec
        from fasa.paths import require_policy

        if self.task is None:
            object.__setattr__(self, "task", self._recorded_task() or "PickCube-v1")
        task_spec(self.task)
        python = policy_format(self.policy_format, "fasa calibrate", ("fasa", "python")).fixed_sampling
        if python and self.policy is None:
            raise UsageError("--policy-format python needs --policy MODULE:FACTORY (or path/to/file.py:FACTORY)")
        resolved = resolve(
            self.policy_dir,
            self.policy_format,
            self._asked_sampler(python),
            self.base_steps,
            command="fasa calibrate",
            allowed=("fasa", "python"),
        )
        object.__setattr__(self, "sampler", resolved.sampler)
        object.__setattr__(self, "base_steps", resolved.base_steps)
        if python:
            from fasa.policies.formats import runs_as_is

            if runs_as_is(str(self.policy)):
                object.__setattr__(self, "engine", "eager")  # it runs as it is
        if self.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {self.episodes=}")
        if not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise UsageError(f"--tolerance must be a finite number > 0, got {self.tolerance=}")
        if self.threads < 1:
            raise UsageError(f"--threads must be >= 1, got {self.threads=}")
        from fasa.sampling.options import check_options

        check_options(self.engine, self.device)
        if self.candidates is None:
            if self.base_steps < 2:
                raise UsageError(f"--base-steps {self.base_steps}: K = 1 leaves no fewer steps to calibrate")
            object.__setattr__(self, "candidates", default_candidates(self.base_steps))
        check_candidates(self.candidates)
        # The files are checked here, so that a wrong path fails before torch and the policy load.
        folder = self.demos_dir
        if not (folder / "meta.json").is_file():
            raise UsageError(
                f"no recorded episodes at {folder} (meta.json missing); run `fasa data --tasks {self._data_task()}"
                f"{'' if folder.parent == DEFAULT_DEMOS_ROOT else f' --root {folder.parent}'}` first"
            )
        if not python:
            require_policy(self.policy_dir)

    def _asked_sampler(self, python: bool) -> str | None:
        """The --sampler the rule is given: ddim, this command's default, stands for "its own" for a python policy
        without use_sampler (a name that policy may not have)."""
        from fasa.policies.formats import load_python_policy

        default = CalibrateArgs.__dataclass_fields__["sampler"].default
        own_only = python and not callable(getattr(load_python_policy(str(self.policy)), "use_sampler", None))
        return None if own_only and self.sampler == default else self.sampler

    def _recorded_task(self) -> str | None:
        """The task of the --demos folder: its meta.json's, else its name (`fasa data` writes ROOT/TASK)."""
        import json

        from fasa.envs.maniskill import TASKS

        if self.demos is None:
            return None
        meta = Path(self.demos) / "meta.json"
        if meta.is_file():
            try:
                return json.loads(meta.read_text()).get("request", {}).get("env_id")
            except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
                return None
        return Path(self.demos).name if Path(self.demos).name in TASKS else None

    def _data_task(self) -> str:
        """The task whose `fasa data` run makes the --demos folder: `fasa data` writes ROOT/TASK."""
        from fasa.envs.maniskill import TASKS

        name = self.demos_dir.name
        return name if name in TASKS else self.task

    @property
    def demos_dir(self) -> Path:
        return Path(self.demos) if self.demos is not None else DEFAULT_DEMOS_ROOT / self.task

    @property
    def policy_dir(self) -> Path:
        from fasa.paths import default_policy_dir

        return Path(self.policy) if self.policy is not None else default_policy_dir(self.task)

    @property
    def out_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        return Path("runs/calibrate") / f"{self.task}-{self.sampler}-{self.base_steps}"


def check_candidates(names: tuple[str, ...]) -> None:
    """Every name parses as a static-N or an adaptive mode, none twice."""
    if not names:
        raise UsageError("--candidates needs at least one schedule")
    if len(set(names)) != len(names):
        raise UsageError(f"--candidates lists a schedule twice, got {list(names)=}")
    for name in names:
        mode = parse_mode(name)
        if mode.kind == "static-match":
            # its N is another mode's mean steps in the simulator; here that is a static-N among the candidates
            raise UsageError(f"--candidates takes static-N and adaptive modes, not static-match, got {name=}")


def _plain(value):
    """An argument as JSON holds it: paths as strings, tuples as lists."""
    if isinstance(value, Path):
        return str(value)
    return list(value) if isinstance(value, tuple) else value


def _finite_or_none(value):
    """JSON has no inf or NaN; such a value is written as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _load_policy(args: CalibrateArgs):
    from fasa.policies.formats import policy_format, prepare_engine
    from fasa.runtime import policy_option

    entry = policy_format(args.policy_format)
    try:
        policy = entry.load(str(args.policy_dir), args.sampler, args.base_steps)
    except ValueError as error:
        raise UsageError(f"--base-steps: {error}") from None
    if policy_option(policy, "uses_images"):
        raise UsageError(f"{args.policy_dir}: a visuomotor policy; fasa calibrate replays state observations only")
    prepare_engine(policy, args.engine, args.device, str(args.policy_dir))
    return policy


def _check_episodes(args: CalibrateArgs, policy, episodes: list[RecordedEpisode], meta: dict) -> None:
    if meta.get("env_id") and meta["env_id"] != args.task:
        raise UsageError(f"the recorded episodes in {args.demos_dir} are of {meta['env_id']}, not {args.task=}")
    trained_on = getattr(policy, "extra", {}).get("training", {}).get("task")
    if trained_on and meta.get("env_id") and trained_on != meta["env_id"]:
        raise UsageError(
            f"the policy was trained on {trained_on}, the recorded episodes in {args.demos_dir} are {meta['env_id']}"
        )
    dims = {e.observations.shape[1] for e in episodes}
    obs_dim = policy_option(policy, "obs_dim")
    if obs_dim is not None and dims != {obs_dim}:
        raise UsageError(f"{args.demos_dir}: observations of {sorted(dims)} dims, the policy takes {obs_dim}")


def _configs(args: CalibrateArgs, policy) -> dict:
    from fasa.modes import runnable_configs

    stats = policy_option(policy, "fasa_stats")
    timesteps = getattr(getattr(policy, "config", None), "num_train_timesteps", None)  # a fasa checkpoint's bound
    return runnable_configs(args.candidates, args.base_steps, stats, timesteps)


def calibrate(args: CalibrateArgs) -> dict:
    """Replay, measure, recommend; write calibration.json and calibration.png into ``args.out_dir``."""
    import torch

    from fasa.io import write_json_atomic

    started = time.time()
    torch.set_num_threads(args.threads)
    policy = _load_policy(args)
    recorded, meta = load_recorded(args.demos_dir)
    eligible = [e for e in recorded if e.seed < EVAL_SEEDS_START]
    if not eligible:
        raise UsageError(f"{args.demos_dir}: every recorded episode is on an evaluation seed (>= {EVAL_SEEDS_START})")
    episodes = eligible[: args.episodes]
    _check_episodes(args, policy, episodes, meta)
    configs = _configs(args, policy)
    if len(episodes) < args.episodes:
        print(f"{args.demos_dir} holds {len(eligible)} usable episodes; replaying all of them", file=sys.stderr)

    measurement = measure(policy, episodes, configs)
    table = candidate_table(measurement, configs, args.tolerance)
    spread = np.asarray(measurement.noise_spread)
    best = recommend(table, args.base_steps)
    if best is None:
        # K itself deviates by nothing: with no candidate within tolerance the policy keeps its K
        best = _keep_k(args.base_steps, "no candidate within tolerance; keep the policy's K")
    safe = safe_end(table, args.base_steps)
    result = {
        "args": {k: _plain(v) for k, v in asdict(args).items()},
        "task": args.task,
        "policy": str(args.policy_dir),
        "sampler": args.sampler,
        "base_steps": args.base_steps,
        # auto: the engine it measured fastest and ran on, by name
        "engine": getattr(getattr(policy, "_traced", None), "chosen", None) or policy_option(policy, "engine"),
        "obs_horizon": policy_option(policy, "obs_horizon"),
        "act_horizon": executed_actions(policy, episodes),
        "demos": {
            "folder": str(args.demos_dir),
            "request": meta.get("request"),
            "episodes_recorded": len(recorded),
            "left_out_eval_seeds": [e.seed for e in recorded if e.seed >= EVAL_SEEDS_START],
            "seeds": [e.seed for e in episodes],
        },
        "requests": len(measurement.episode),
        "deviation": DEVIATION_NOTE,
        "noise_spread": {**_quantiles(spread), "what": SPREAD_NOTE},
        "tolerance": args.tolerance,
        "force": FORCE_NOTE,
        "range": {"fastest": best, "safe": safe, "safe_tolerance": SAFE_TOLERANCE},
        "recommended": {**safe, "why": RECOMMENDATION_NOTE},
        "best_static": recommend(table, args.base_steps, "static"),
        "best_adaptive": recommend(table, args.base_steps, "adaptive"),
        "candidates": table,
        "plot": PLOT_FILE,
        "threads": args.threads,
        "wall_time_s": round(time.time() - started, 1),
    }
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    plot_calibration(result, out / PLOT_FILE)
    write_json_atomic(out / CALIBRATION_FILE, _finite_or_none(result))
    print("\n" + format_table(result))
    print(f"\n{CALIBRATION_FILE} and {PLOT_FILE} in {out}")
    return result
