"""`fasa tune`'s arguments (:class:`TuneArgs`): checked, resolved to the candidates, and the `fasa eval` arguments
of the same run (its episodes run through `fasa eval`'s machinery)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fasa.errors import UsageError
from fasa.tuning.candidates import default_adaptive
from fasa.tuning.sequential import MU_TOP


@dataclass(frozen=True)
class TuneArgs:
    """Find the fastest schedule that keeps the fixed-K baseline's success (paired episodes in the simulator),
    and write it to schedule.json.

    Procedure: anytime-valid bisection. Each candidate's paired success difference to the baseline gets a
    betting confidence sequence (Waudby-Smith and Ramdas 2024), valid at every look. Bisection over N tests the
    midpoint first and moves to fewer steps only after a keep, so the first schedule it could keep wrongly is one
    whose kept ancestors were all right; such schedules never lie in one another's left subtree, and alpha = 5 % is
    split before any episode runs so that every such set holds at most its part (weighted Bonferroni over the
    left-antichains of the bisection tree; each adaptive candidate gets the root's share). So the chance that
    the answer truly loses more than --margin points is at most 5 %, however many looks the search takes and
    whether or not success is monotone in N. Dropping a schedule that has clearly lost, or giving up on one that
    cannot be kept by --max-pairs, only steers the search; the monotonicity it assumes is checked on the episodes
    and reported.
    """

    task: str = "PickCube-v1"
    """ManiSkill3 env id or Meta-World MT10 task (as `fasa eval --task`)."""
    policy: Path | None = None
    """Policy checkpoint folder; default the shipped checkpoints/TASK."""
    sampler: str | None = None
    """As `fasa eval --sampler`; default the policy's own."""
    base_steps: int | None = None
    """K of the baseline; as `fasa eval --base-steps`."""
    candidates: tuple[str, ...] | None = None
    """Candidate modes: static-N (1 <= N < K), `statics` (every one of them), or any adaptive `fasa eval` mode
    name (fasa-plus[min=4], probe[min=3,tau=0.004], ...). Default: statics and fasa-plus-probe[min=ceil(K/4)]
    (where the policy has fasa_stats)."""
    margin: float = 5.0
    """Points of success a kept schedule may lose at most: kept = the paired difference's lower 95 % bound
    (always-valid, alpha split over the candidates) >= -MARGIN."""
    max_episodes: int = 3000
    """All episodes of the search (baseline included); at it the search stops and answers with what is kept."""
    max_pairs: int = 400
    """Paired episodes after which a candidate not yet kept counts as not kept."""
    block: int = 10
    """Paired episodes between two decisions (the test is valid at every look; a block of at least the
    number of workers keeps them busy)."""
    confirm_pairs: int = 100
    """Paired episodes of the confirmation that ends the search: the answer runs once more beside the baseline on
    this many fresh seeds (after the search's, from SEED + MAX_PAIRS) and stands only if the paired difference's
    plain 95 % lower bound is at least -MARGIN; else the next kept candidate with more calls is confirmed on seeds
    of its own. Not counted in --max-episodes. 0 skips it (the schedule is then written unconfirmed)."""
    seed: int = 5000
    """Pair i runs on env seed SEED + i in every mode. The default keeps the search's episodes apart from
    `fasa eval`'s (from 1000): the chosen schedule was selected on these seeds, so its success here is biased
    upward, and `fasa eval --schedule` on eval's seeds checks it on episodes the search never saw."""
    workers: int = 1
    """Episodes at once (as `fasa eval --workers`)."""
    backend: str = "process"
    """process or ray (as `fasa eval --backend`)."""
    address: str | None = None
    """--backend ray: the cluster (as `fasa eval --address`)."""
    threads: int = 1
    """torch threads per worker."""
    trace: bool | None = None
    """Traced (default) or eager denoiser (as `fasa eval --trace`)."""
    engine: str | None = None
    """What computes the denoiser calls (as `fasa eval --engine`: eager, traced, onnxruntime, openvino, auto);
    a resumed run keeps the engine it recorded."""
    device: str = "cpu"
    """Where torch samples (as `fasa eval --device`): cpu or cuda."""
    max_episode_steps: int | None = None
    """Cap on an episode's env steps; default the task's horizon."""
    out: Path | None = None
    """Result folder; default runs/tune/TASK-SAMPLER-K."""

    def __post_init__(self) -> None:
        if not 0 < self.margin < 100 * MU_TOP:
            raise UsageError(f"--margin must be in (0, {100 * MU_TOP:g}) points, got {self.margin}")
        if self.confirm_pairs == 1 or self.confirm_pairs < 0:
            raise UsageError(f"--confirm-pairs must be 0 (no confirmation) or >= 2, got {self.confirm_pairs}")
        if self.max_pairs < 1 or self.block < 1 or self.max_episodes < 2:
            raise UsageError(
                f"--max-pairs and --block must be >= 1, --max-episodes >= 2, got {self.max_pairs}, {self.block}, "
                f"{self.max_episodes}"
            )
        probe = self._eval_args(("baseline",))  # resolves sampler and K (and checks the task, workers, ...)
        object.__setattr__(self, "sampler", probe.sampler)
        object.__setattr__(self, "base_steps", probe.base_steps)
        object.__setattr__(self, "candidates", self._resolve_candidates(probe))

    def _eval_args(self, modes: tuple[str, ...]):
        from fasa.eval.args import EvalArgs

        return EvalArgs(
            task=self.task,
            modes=modes,
            episodes=self.max_pairs,
            seed=self.seed,
            out=self.out_dir if self.base_steps is not None else None,
            sampler=self.sampler,
            base_steps=self.base_steps,
            policy=self.policy,
            workers=self.workers,
            backend=self.backend,
            address=self.address,
            max_episode_steps=self.max_episode_steps,
            threads=self.threads,
            trace=self.trace,
            engine=self.engine,
            device=self.device,
        )

    def _resolve_candidates(self, probe) -> tuple[str, ...]:
        from fasa.modes import is_adaptive, parse_mode

        k = probe.base_steps
        names = self.candidates
        if names is None:
            names = ("statics", *default_adaptive(k, probe.sampler, _stats(probe.policy_dir), probe.policy_format))
        resolved: list[str] = []
        for name in names:
            if name == "statics":
                resolved += [f"static-{n}" for n in range(1, k)]
                continue
            mode = parse_mode(name)
            if mode.kind == "static" and not 1 <= mode.steps < k:
                raise UsageError(f"--candidates {name}: a static candidate needs 1 <= N < K={k}")
            if mode.kind != "static" and not is_adaptive(name):
                raise UsageError(
                    f"--candidates {name}: a candidate is static-N or an adaptive mode (the baseline is always run)"
                )
            resolved.append(name)
        resolved = list(dict.fromkeys(resolved))
        if not resolved:
            raise UsageError("--candidates: no candidate to tune")
        return tuple(resolved)

    @property
    def out_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        return Path("runs/tune") / f"{self.task}-{self.sampler}-{self.base_steps}"

    def eval_args(self):
        """The `fasa eval` arguments of the same run (every candidate and the baseline as its modes)."""
        return self._eval_args(("baseline", *self.candidates))

    def command(self) -> str:
        """The command line that regenerates this run."""
        defaults = TuneArgs.__dataclass_fields__
        parts = [f"fasa tune --task {self.task}", f"--policy {self.eval_args().policy_dir}"]
        parts.append(f"--sampler {self.sampler} --base-steps {self.base_steps}")
        if self.candidates != TuneArgs(**{**self._fields(), "candidates": None}).candidates:
            parts.append("--candidates " + " ".join(f"'{c}'" if "[" in c else c for c in self.candidates))
        options = (
            "margin",
            "max_episodes",
            "max_pairs",
            "block",
            "confirm_pairs",
            "seed",
            "workers",
            "max_episode_steps",
            "engine",
        )
        for name in (*options, "device"):
            value = getattr(self, name)
            if value != defaults[name].default:
                parts.append(
                    f"--{name.replace('_', '-')} {value:g}"
                    if isinstance(value, float)
                    else f"--{name.replace('_', '-')} {value}"
                )
        parts.append(f"--out {self.out_dir}")
        return " ".join(parts)

    def _fields(self) -> dict:
        return {name: getattr(self, name) for name in TuneArgs.__dataclass_fields__}


def _stats(folder: Path) -> dict | None:
    from fasa.io import read_json_object

    try:
        return read_json_object(Path(folder) / "config.json").get("fasa_stats")
    except Exception:
        return None  # the run reports the folder when it loads it


__all__ = ["TuneArgs", "default_adaptive"]
