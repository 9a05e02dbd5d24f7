"""`fasa calibrate`: how few denoising steps a policy can take, measured on recorded observations.

No simulator: the recorded episodes (the demonstrations `fasa data` makes, or any episodes
recorded in the same format) are replayed request by request as a rollout would see them
(a request every ``act_horizon`` steps, the last ``obs_horizon`` observations stacked, the
first one repeated at the start). At each request the policy encodes once, samples the
reference chunk at its K steps, and every candidate schedule samples its own chunk from the
same encoding and the same noise seed (``request_seed``, as in `fasa eval`). A candidate's
deviation is the mean absolute difference of its executed actions from the reference's.

A deviation means little alone, so it is compared with the policy's own sampling spread:
``noise_spread`` is the mean absolute difference between two K-step chunks of the same
observation drawn with different noise. A schedule whose deviation is well below it moves
the actions less than a fresh noise draw at K steps would. The candidate with the fewest mean
steps whose mean deviation is at most ``tolerance`` x noise_spread is the fast end of a range.

Held against the simulator's static curves (results/calibrate/validation.json, python -m
fasa.tuning.calibration_check), that fast end loses success, and no open-loop criterion is both
safe and within 2x of the simulator's answer on the held-out policies. So ``recommended`` is the
range's safe end: the fewest static N such that it and every slower static candidate have the
upper 95 % end of their mean deviation at most ``SAFE_TOLERANCE`` x noise_spread (the tolerance
that was never faster than the simulator on the fit split). `fasa tune` measures the answer.

What this does not measure: task success. The observations are the recorder's (often a
motion planner's), not the policy's own closed-loop states, and the recordings carry no
contact forces, so adaptive candidates run force-free here. `fasa eval` in the simulator is
the check of a recommendation.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fasa.errors import UsageError
from fasa.eval.modes import is_adaptive, parse_mode
from fasa.policies.formats import policy_format
from fasa.policies.loading import resolve
from fasa.runtime import policy_option

DEFAULT_CANDIDATES = (*(f"static-{n}" for n in range(1, 9)), "fasa-plus", "fasa-plus[min=3]", "fasa-plus[min=4]")
DEFAULT_DEMOS_ROOT = Path("data/demos")
CALIBRATION_FILE = "calibration.json"
PLOT_FILE = "calibration.png"
EVAL_SEEDS_START = 1000
"""`fasa eval`'s first env seed: recorded episodes on seeds from here on are left out, so that a
calibration never looks at the episodes an evaluation later scores."""
BOOTSTRAP_RESAMPLES = 2000
SAFE_TOLERANCE = 0.2
"""The safe end's tolerance on the upper 95 % end of mean deviation / noise_spread: the largest whose
answer was never faster than the simulator's fastest kept N on the fit split of
results/calibrate/validation.json."""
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
    candidates: tuple[str, ...] = DEFAULT_CANDIDATES
    """Schedules to measure, named as `fasa eval --modes`: static-N, or an adaptive mode (fasa,
    fasa-plus, fasa-plus[min=3], ...)."""
    episodes: int = 20
    """Recorded episodes to replay (the first ones; fewer when the folder holds fewer)."""
    tolerance: float = 0.5
    """A candidate qualifies when its mean deviation is at most TOLERANCE x noise_spread."""
    out: Path | None = None
    """Result folder; default runs/calibrate/TASK-SAMPLER-K."""
    threads: int = 1
    """torch CPU threads."""
    engine: str = "traced"
    """What computes the denoiser calls: eager, traced, onnxruntime, openvino or auto (fasa.sampling.engines)."""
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


# -- recorded episodes --------------------------------------------------------------------


@dataclass
class RecordedEpisode:
    seed: int
    """The env seed the episode was recorded on (its requests' noise seeds derive from it)."""
    observations: np.ndarray
    """(L + 1, obs_dim): the observation before each of the L recorded actions, and the last one."""


def _episode_seed(episode: dict) -> int | None:
    seed = episode.get("episode_seed", (episode.get("reset_kwargs") or {}).get("seed"))
    if isinstance(seed, list):  # a vectorized recorder writes one seed per sub-env
        seed = seed[0] if seed else None
    return None if seed is None else int(seed)


def load_recorded(folder: Path) -> tuple[list[RecordedEpisode], dict]:
    """The successful episodes of a `fasa data` folder with their env seeds, and the folder's meta.json."""
    import json

    from fasa.data.demos import load_demos

    observations, _, meta = load_demos(folder)
    index = json.loads((Path(folder) / meta["file"]).with_suffix(".json").read_text())
    # load_demos keeps the episodes that succeeded, in file order: the same filter gives their seeds
    kept = [episode for episode in index["episodes"] if episode.get("success", True)]
    seeds = [_episode_seed(episode) for episode in kept]
    if len(kept) != len(observations) or None in seeds:
        raise UsageError(f"{folder}: the episode index names no env seed (episode_seed) for every episode")
    meta = {**meta, "env_id": (meta.get("request") or {}).get("env_id") or index.get("env_info", {}).get("env_id")}
    return [RecordedEpisode(seed, obs) for seed, obs in zip(seeds, observations, strict=True)], meta


def request_observations(observations: np.ndarray, obs_horizon: int, act_horizon: int) -> Iterator[np.ndarray]:
    """The stacked observation of each request, as `fasa eval`'s rollout builds it.

    A request comes every ``act_horizon`` recorded steps while actions remain; it sees the last
    ``obs_horizon`` observations, the first one repeated before the episode's start.
    """
    for t in range(0, len(observations) - 1, act_horizon):
        yield observations[[max(0, t - obs_horizon + 1 + i) for i in range(obs_horizon)]]


# -- measurement --------------------------------------------------------------------------


@dataclass
class Trace:
    """One candidate's per-request record over all replayed requests."""

    steps: list[int] = field(default_factory=list)
    deviation: list[float] = field(default_factory=list)
    fallbacks: int = 0
    retries: int = 0


@dataclass
class Measurement:
    episode: list[int]
    """Per request: the index of its episode among the replayed ones."""
    noise_spread: list[float]
    traces: dict[str, Trace]


def _mean_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


class _Chunks:
    """One request's chunks by step count: same encoding, same noise, so a step count samples once."""

    def __init__(self, policy, encoding, seed: int) -> None:
        self.policy, self.encoding, self.seed = policy, encoding, seed
        self.cache: dict[int, np.ndarray] = {}

    def __call__(self, steps: int) -> np.ndarray:
        import torch

        if steps not in self.cache:
            generator = torch.Generator().manual_seed(self.seed)
            self.cache[steps] = self.policy.generate(self.encoding, steps, generator)
        return self.cache[steps]


def executed_actions(policy, episodes: list[RecordedEpisode]) -> int:
    """Actions a request executes (a request every that many recorded steps): the policy's ``action_shape``, else
    the length of the chunk it samples for the first request (one denoising step, as a rollout executes it whole)."""
    import torch

    shape = policy_option(policy, "action_shape")
    if shape is not None:
        return int(shape[0])
    first = episodes[0].observations[[0] * policy_option(policy, "obs_horizon")]
    return len(policy.generate(policy.encode(first), 1, torch.Generator().manual_seed(0)))


def measure(policy, episodes: list[RecordedEpisode], configs: dict, progress: bool = True) -> Measurement:
    """Replay ``episodes`` through ``policy`` (at its sampler and base_steps) for each candidate.

    ``configs``: candidate name -> its FASAConfig (a static-N one runs N steps on every request).
    """
    import torch
    from tqdm import tqdm

    from fasa.controller import FASAController
    from fasa.eval.rollout import request_seed
    from fasa.feedback import Feedback
    from fasa.probe import probe_range

    obs_horizon, act_horizon = policy_option(policy, "obs_horizon"), executed_actions(policy, episodes)
    k = policy.base_steps
    requests = sum(len(range(0, len(e.observations) - 1, act_horizon)) for e in episodes)
    adaptive = {name for name in configs if is_adaptive(name)}
    result = Measurement(episode=[], noise_spread=[], traces={name: Trace() for name in configs})
    bar = tqdm(total=requests, desc="calibrate", unit="req", disable=not progress)
    for number, episode in enumerate(episodes):
        controllers = {name: FASAController(configs[name]) for name in adaptive}  # a new one is a reset
        stacks = request_observations(episode.observations, obs_horizon, act_horizon)
        for request, stack in enumerate(stacks):
            encoding = policy.encode(stack)
            seed = request_seed(episode.seed, request)
            chunk = _Chunks(policy, encoding, seed)
            # The second K-step chunk draws the noise that follows the reference's on the request's
            # generator: independent of it, and of every other request's (torch seeds only 32 bits,
            # so an offset seed could collide with another request's).
            generator = torch.Generator().manual_seed(seed)
            reference = chunk.cache[k] = policy.generate(encoding, k, generator)
            other = policy.generate(encoding, k, generator)
            result.episode.append(number)
            result.noise_spread.append(_mean_abs(other, reference))
            feedback = Feedback(qpos=encoding.qpos, qvel=encoding.qvel, vision=encoding.vision, force=None)
            for name, config in configs.items():
                trace = result.traces[name]
                if name in adaptive:
                    decision = controllers[name].step(feedback)
                    steps = decision.steps
                    trace.fallbacks += int(decision.fallback)
                else:
                    steps = config.max_steps
                if config.probe_tau is not None and not decision.fallback:
                    # as FASARuntime does: the probe picks in the decided range, its calls are the cost
                    lo, hi = probe_range(config, decision)
                    probed = torch.Generator().manual_seed(seed)
                    actions, outcome = policy.generate_probed(encoding, config.probe_tau, lo, hi, probed)
                    steps = outcome.calls
                else:
                    actions = chunk(steps)
                if not np.isfinite(actions).all():
                    # as FASARuntime does: once more at max_steps from the same noise
                    trace.retries += 1
                    steps = config.max_steps
                    actions = chunk(steps)
                    if not np.isfinite(actions).all():
                        raise FloatingPointError(
                            f"{name}: non-finite actions at episode seed {episode.seed}, request {request}"
                        )
                trace.steps.append(steps)
                trace.deviation.append(_mean_abs(actions, reference))
            bar.update(1)
    bar.close()
    return result


# -- summary ------------------------------------------------------------------------------


def _quantiles(values: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(np.mean(values)),
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
    }


def _relative_ci95(deviation: np.ndarray, spread: np.ndarray, episode: np.ndarray) -> list[float]:
    """95 % interval of mean deviation / mean noise_spread, resampling whole episodes (their requests
    are correlated, so resampling requests would claim more certainty than the episodes hold)."""
    episodes = int(episode.max()) + 1
    dev_sums = np.bincount(episode, weights=deviation, minlength=episodes)
    spread_sums = np.bincount(episode, weights=spread, minlength=episodes)
    rng = np.random.default_rng(0)
    counts = rng.multinomial(episodes, np.full(episodes, 1 / episodes), size=BOOTSTRAP_RESAMPLES)
    ratios = (counts @ dev_sums) / np.maximum(counts @ spread_sums, np.finfo(float).tiny)
    return [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]


def _ratio(value: float, scale: float) -> float:
    # a policy whose chunks ignore the noise has no spread: any deviation at all is then infinitely large
    if scale > 0:
        return value / scale
    return 0.0 if value == 0 else math.inf


def candidate_table(measurement: Measurement, configs: dict, tolerance: float) -> dict[str, dict]:
    """Per candidate: its steps, deviation (absolute and over noise_spread) and whether it qualifies."""
    spread = np.asarray(measurement.noise_spread)
    episode = np.asarray(measurement.episode)
    scale = float(np.mean(spread))
    table = {}
    for name, trace in measurement.traces.items():
        deviation = np.asarray(trace.deviation)
        absolute = _quantiles(deviation)
        relative = {key: _ratio(value, scale) for key, value in absolute.items()}
        table[name] = {
            "kind": "adaptive" if is_adaptive(name) else "static",
            "mean_steps": float(np.mean(trace.steps)),
            "steps_range": [int(min(trace.steps)), int(max(trace.steps))],
            "deviation": absolute,
            "relative": relative,
            "relative_mean_ci95": _relative_ci95(deviation, spread, episode) if scale > 0 else None,
            "within_tolerance": bool(relative["mean"] <= tolerance),
            "fallbacks": trace.fallbacks,
            "retries": trace.retries,
            "config": configs[name].to_dict(),
        }
    return table


def _choice(name: str, row: dict, base_steps: int) -> dict:
    choice = {
        "candidate": name,
        "kind": row["kind"],
        "mean_steps": row["mean_steps"],
        "step_ratio": base_steps / row["mean_steps"],
        "deviation": row["deviation"]["mean"],
        "relative_deviation": row["relative"]["mean"],
        "relative_mean_ci95": row["relative_mean_ci95"],
    }
    if row["kind"] == "static":
        choice["steps"] = row["config"]["max_steps"]
    else:
        choice["floor"] = row["config"]["min_steps"]
    return choice


def recommend(table: dict[str, dict], base_steps: int, kind: str | None = None) -> dict | None:
    """The fewest-mean-steps candidate (of ``kind``, or any) within tolerance; None where none is.

    Ties go to the smaller deviation, then to the name, so the choice never depends on the order.
    """
    rows = [
        (row["mean_steps"], row["relative"]["mean"], name)
        for name, row in table.items()
        if row["within_tolerance"] and (kind is None or row["kind"] == kind)
    ]
    if not rows:
        return None
    name = min(rows)[2]
    return _choice(name, table[name], base_steps)


def safe_end(table: dict[str, dict], base_steps: int) -> dict:
    """The fewest static N such that it and every slower static candidate have the upper 95 % end of their
    mean relative deviation at most SAFE_TOLERANCE (the policy's K where none is)."""
    statics = sorted((row["mean_steps"], name) for name, row in table.items() if row["kind"] == "static")
    safe = None
    for _, name in reversed(statics):
        row = table[name]
        upper = row["relative_mean_ci95"][1] if row["relative_mean_ci95"] else row["relative"]["mean"]
        if upper > SAFE_TOLERANCE:
            break
        safe = name
    if safe is None or table[safe]["mean_steps"] >= base_steps:
        return _keep_k(base_steps, "no static candidate is within the safe tolerance; keep the policy's K")
    return _choice(safe, table[safe], base_steps)


def _keep_k(base_steps: int, note: str) -> dict:
    return {
        "candidate": f"static-{base_steps}",
        "kind": "static",
        "mean_steps": float(base_steps),
        "step_ratio": 1.0,
        "deviation": 0.0,
        "relative_deviation": 0.0,
        "relative_mean_ci95": None,
        "steps": base_steps,
        "note": note,
    }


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


# -- plot and table -----------------------------------------------------------------------


def _plottable(value: float) -> float:
    return value if math.isfinite(value) else math.nan


def plot_calibration(result: dict, path: Path) -> Path:
    """Deviation / noise_spread against mean steps: static schedules as a curve, adaptive ones as points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = result["candidates"]
    fig, ax = plt.subplots(figsize=(6.5, 4.5))

    def errors(rows: list[dict]) -> list[list[float]] | None:
        if any(r["relative_mean_ci95"] is None for r in rows):
            return None
        return [
            [r["relative"]["mean"] - r["relative_mean_ci95"][0] for r in rows],
            [r["relative_mean_ci95"][1] - r["relative"]["mean"] for r in rows],
        ]

    static = sorted((row["mean_steps"], name) for name, row in table.items() if row["kind"] == "static")
    if static:
        rows = [table[name] for _, name in static]
        x = [r["mean_steps"] for r in rows]
        y = [_plottable(r["relative"]["mean"]) for r in rows]
        ax.errorbar(x, y, yerr=errors(rows), fmt="-s", color="gray", capsize=2, label="static-N")
        for xi, yi, (_, name) in zip(x, y, static, strict=True):
            ax.annotate(name.removeprefix("static-"), (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
    for i, (name, row) in enumerate((n, r) for n, r in table.items() if r["kind"] == "adaptive"):
        ax.errorbar(
            row["mean_steps"],
            _plottable(row["relative"]["mean"]),
            yerr=errors([row]),
            fmt="o",
            color=f"C{i}",
            capsize=3,
            label=name,
        )
    ax.axhline(result["tolerance"], color="C3", ls="--", lw=1, label=f"tolerance {result['tolerance']:g}")
    recommended = result["recommended"]
    if recommended["candidate"] in table:
        ax.plot(
            recommended["mean_steps"], recommended["relative_deviation"], marker="*", ms=16, mfc="none",
            mec="k", ls="none", label=f"recommended: {recommended['candidate']}",
        )  # fmt: skip
    ax.set_xlabel("mean denoising steps per request")
    ax.set_ylabel("mean deviation from K steps / noise_spread")
    ax.set_title(
        f"{result['task']}, {result['sampler']} K={result['base_steps']}: {result['requests']} requests, "
        f"{len(result['demos']['seeds'])} recorded episodes",
        fontsize=9,
    )
    # linear up to the tolerance, logarithmic above: the few-step schedules deviate by orders of
    # magnitude more than the ones near the line, which a linear axis would flatten onto it
    ax.set_yscale("symlog", linthresh=result["tolerance"])
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(result: dict) -> str:
    """The candidates sorted by mean steps, and the recommendations."""
    table = result["candidates"]
    width = max(len(name) for name in table) + 2
    header = (
        f"{'candidate':<{width}} {'steps':>6} {'dev mean':>9} {'median':>8} {'p95':>8} {'/spread':>8} {'95% CI':>13}"
    )
    lines = [
        f"{result['task']}, {result['sampler']} K={result['base_steps']}: {result['requests']} requests; "
        f"noise_spread {result['noise_spread']['mean']:.4f}, tolerance {result['tolerance']:g} x noise_spread",
        header,
        "-" * len(header),
    ]
    for name, row in sorted(table.items(), key=lambda item: (item[1]["mean_steps"], item[0])):
        d, ci = row["deviation"], row["relative_mean_ci95"]
        interval = f"{ci[0]:.2f}-{ci[1]:.2f}" if ci else "-"
        mark = " *" if row["within_tolerance"] else ""
        lines.append(
            f"{name:<{width}} {row['mean_steps']:>6.2f} {d['mean']:>9.4f} {d['median']:>8.4f} {d['p95']:>8.4f} "
            f"{row['relative']['mean']:>8.2f} {interval:>13}{mark}"
        )
    lines.append("-" * len(header))
    lines.append("* within tolerance")
    rows = {"fastest": result["range"]["fastest"], **{k: result[k] for k in ("best_static", "best_adaptive")}}
    rows["recommended"] = result["recommended"]
    for key, choice in rows.items():
        if choice is None:
            lines.append(f"{key + ':':<15} none within tolerance")
            continue
        lines.append(
            f"{key + ':':<15} {choice['candidate']} ({choice['mean_steps']:.2f} mean steps, "
            f"{choice['relative_deviation']:.2f} x noise_spread)"
        )
    lines.append(
        f"recommended is the range's safe end (upper 95 % end of the deviation <= {SAFE_TOLERANCE:g} x noise_spread); "
        "`fasa tune` measures the fastest schedule that keeps success in the simulator"
    )
    return "\n".join(lines)


# -- the command --------------------------------------------------------------------------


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
    from fasa.eval.modes import runnable_configs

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
        "unet": policy_option(policy, "engine"),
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


__all__ = [
    "CALIBRATION_FILE",
    "DEFAULT_CANDIDATES",
    "PLOT_FILE",
    "CalibrateArgs",
    "Measurement",
    "RecordedEpisode",
    "calibrate",
    "candidate_table",
    "check_candidates",
    "format_table",
    "load_recorded",
    "measure",
    "plot_calibration",
    "recommend",
    "request_observations",
    "safe_end",
]
