"""`fasa eval`'s arguments (:class:`EvalArgs`): read, checked and resolved against the policy or the server,
and the request they make, which run.json records and a resumed run must repeat.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import fasa.adapters.lerobot_format  # noqa: F401  (registers --policy-format lerobot before FORMATS is read)
from fasa.errors import UsageError
from fasa.modes import check_modes, help_text, parse_mode
from fasa.policies.formats import FORMATS, policy_format
from fasa.policies.loading import resolve

POLICY_FORMATS = tuple(FORMATS)


class _DefaultModes(tuple):
    """The modes run when --modes is left out; its own type, so that an explicit ``--modes baseline fasa`` (a plain
    tuple) is told apart from the default (--server then runs the server's mode instead)."""


DEFAULT_MODES = _DefaultModes(("baseline", "fasa"))

SERVER_REPLY_TIMEOUT_S = 60.0
"""--server: seconds a worker waits for one reply by default (a request takes milliseconds; a loaded server
queues it for a few batches at most)."""


def schedule_digests(modes: tuple[str, ...] | list[str]) -> dict[str, str]:
    """The sha256 of the bytes of each ``schedule:PATH`` mode's file, by mode name: a path names a file that may
    change, the digest what ran. A file that cannot be read is a one-line UsageError."""
    import hashlib

    digests = {}
    for mode in modes:
        path = parse_mode(mode).schedule
        if path is None:
            continue
        try:
            digests[mode] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        except OSError as error:
            raise UsageError(f"{path}: cannot read the schedule file ({error.strerror or error})") from None
    return digests


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate FASA modes on a ManiSkill3 or Meta-World task with a trained Diffusion Policy (paired episodes)."""

    task: str = "PickCube-v1"
    """ManiSkill3 env id (PickCube-v1, PushCube-v1, StackCube-v1) or Meta-World MT10 task (pick-place-v3, ...;
    metaworld/pick-place-v3 is the same)."""
    modes: tuple[str, ...] = DEFAULT_MODES
    """Evaluation modes (see the list above); static-match:MODE runs after MODE at its mean steps."""
    episodes: int = 100
    seed: int = 1000
    """Episode i uses env seed SEED + i (training demonstrations use seeds below 1000)."""
    out: Path | None = None
    """Result folder; default runs/eval/TASK-SAMPLER-K."""
    sampler: str | None = None
    """ddpm, ddim or dpm (DPM-Solver++) for a diffusion policy, euler for a flow policy; default the one rule of
    every command (fasa.policies.loading): the schedule's (--schedule, or a schedule:PATH among --modes), else the
    policy's own (the U-Net's: ddpm)."""
    base_steps: int | None = None
    """K of the baseline; default --schedule's K with its sampler, else the policy's own K with its own sampler
    (the U-Net's 100 DDPM steps, the DiT's 5 DPM-Solver++ steps, flow's 10 Euler steps), else 100 for ddpm and
    16 for the others (a LeRobot policy on another sampler than its own: once 10, now these)."""
    policy: Path | None = None
    """Policy checkpoint folder; default the shipped checkpoints/TASK."""
    policy_format: str = "fasa"
    """fasa: a checkpoint of this project. lerobot: a LeRobot DiffusionPolicy as LeRobot saves it (the
    pretrained_model folder: config.json, model.safetensors, the processor files; --policy required), trained on
    `fasa export-lerobot` data; it runs wrapped in fasa.adapters.lerobot.FASALeRobotPolicy with LeRobot's own
    pre/postprocessor, sampler ddpm or ddim (LeRobot's noise_scheduler_type) at --base-steps, eagerly, in the same
    harness. Needs LeRobot's venv with ManiSkill3 (`make lerobot-sim`; .venv-lerobot/bin/fasa eval ...). python: your
    own FASAPolicy, --policy MODULE:FACTORY or path/to/file.py:FACTORY (the factory is called with no arguments); it
    samples with its own sampler and K unless it has use_sampler, on its own engine unless it has use_engine."""
    workers: int = 1
    """Episodes run at once, one worker each (a process, or a Ray actor; with processes no more than the
    machine's cores)."""
    backend: str = "process"
    """Where episodes run: process (a local process pool) or ray (Ray actors, each holding an env and a
    policy; `pip install fasa[ray]`). Both give the same episodes, and a run resumes on either."""
    address: str | None = None
    """--backend ray: the Ray cluster to run on (HEAD_IP:6379, as `ray start --head` prints it, or auto);
    default $RAY_ADDRESS, else a local Ray instance of WORKERS x THREADS CPUs."""
    server: str | None = None
    """Send every request to a running `fasa serve` at this URL (ws://HOST:PORT) instead of running the policy
    here: the same paired episodes (env seeds, request seeds) on the server's policy, mode, sampler and K
    (--modes, --sampler and --base-steps default to the server's and must agree with it). latency_ms is then
    the round trip; the episode lines and the summary hold the server's own infer_ms and queue_ms beside it.
    The server is first asked when the run starts (not while the arguments are read)."""
    api_key: str | None = None
    """--server: sent as `Authorization: Api-Key KEY`; default $FASA_API_KEY when set."""
    server_timeout: float = SERVER_REPLY_TIMEOUT_S
    """--server: seconds a worker waits for one reply; a server silent that long stops the run with one line."""
    max_episode_steps: int | None = None
    """Cap on an episode's env steps; default the task's own horizon (ManiSkill3's per task,
    Meta-World's 500). Every mode of a run shares it, so the comparison stays paired."""
    threads: int = 1
    """torch threads per worker."""
    schedule: Path | None = None
    """A schedule.json of `fasa tune`: runs it as one more mode (schedule:PATH) beside --modes, on its own sampler
    and K unless --sampler/--base-steps say otherwise (a schedule tuned on another sampler or K is refused).
    run.json and the summary record the sha256 of every schedule file a run's modes name (schedule_sha256)."""
    force: bool = False
    """Run a --schedule tuned for other weights than --policy's (refused otherwise)."""
    trace: bool | None = None
    """Sample through a traced, frozen denoiser (same actions, faster), or eagerly (False).
    Default: traced for a new run; a resumed run keeps what its run.json records, so the
    latencies inside one run are never mixed."""
    engine: str | None = None
    """What computes the denoiser calls (fasa.sampling.engines): eager, traced (--trace's two), onnxruntime,
    openvino or auto (the fastest per batch size, measured at load). An engine that cannot be had falls back
    to traced with one line. Default as --trace; a resumed run keeps its run.json's."""
    device: str = "cpu"
    """cpu, or cuda (torch on the GPU; a one-line error without one)."""
    delay: int = 0
    """Control steps from a request to its chunk (the inference latency, in steps, deterministic): the episode
    runs on while a chunk is computed, as a real robot's would. 0: today's synchronous rollout, bit for bit, in
    every --execution. At most pred_horizon - (obs_horizon - 1) - act_horizon (7 for the shipped U-Nets)."""
    execution: Literal["sync", "naive", "rtc"] = "sync"
    """How chunks run at a --delay (fasa.request): sync holds the robot for the delay (stall steps, counted in
    the episode's steps); naive runs the previous chunk on meanwhile, then the new one from the index matching the
    time; rtc as naive, with the new chunk inpainted to agree with the actions run meanwhile and pulled toward the
    previous one (real-time chunking's soft mask). Every mode runs with it: the mode decides the step count."""

    def __post_init__(self) -> None:
        from fasa.envs.registry import check_task

        object.__setattr__(self, "_modes_given", not isinstance(self.modes, _DefaultModes))

        object.__setattr__(self, "task", check_task(self.task))
        from fasa.schedule_file import read_schedule

        if self.schedule is not None:  # the tuned schedule is one more mode, on its own sampler and K by default
            from fasa.modes import SCHEDULE_PREFIX

            read_schedule(self.schedule)
            if f"{SCHEDULE_PREFIX}{self.schedule}" not in self.modes:
                object.__setattr__(self, "modes", (*self.modes, f"{SCHEDULE_PREFIX}{self.schedule}"))
        # --schedule, or a schedule:PATH among --modes: the sampler and K it was tuned on are the defaults
        named = [parse_mode(m).schedule for m in self.modes if parse_mode(m).kind == "schedule"]
        tuned = read_schedule(named[0]) if named else None
        if self.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {self.episodes}")
        entry = policy_format(self.policy_format, "fasa eval")
        if entry.name == "lerobot" and self.policy is None:
            raise UsageError("--policy-format lerobot needs --policy (LeRobot's pretrained_model folder)")
        if entry.name == "python" and self.policy is None:
            raise UsageError("--policy-format python needs --policy MODULE:FACTORY (or path/to/file.py:FACTORY)")
        if self.server is not None:  # the server's sampler, K and mode are the run's: read in resolve_server
            if tuned is not None:
                object.__setattr__(self, "sampler", self.sampler or tuned.sampler)
                object.__setattr__(self, "base_steps", self.base_steps or tuned.base_steps)
            self._check_server_options()
            if self.base_steps is not None and self.base_steps < 1:
                raise UsageError(f"--base-steps must be >= 1, got {self.base_steps}")
        else:
            resolved = resolve(
                self.policy_dir,
                self.policy_format,
                self.sampler,
                self.base_steps,
                tuned=None if tuned is None else (tuned.sampler, tuned.base_steps),
                command="fasa eval",
            )
            object.__setattr__(self, "sampler", resolved.sampler)
            object.__setattr__(self, "base_steps", resolved.base_steps)
        if entry.name == "lerobot":
            if self.trace:
                raise UsageError("--trace: a LeRobot policy runs LeRobot's own modules, or --engine's")
            # LeRobot's eager module, unless --engine puts the U-Net's calls on one of fasa's engines
            object.__setattr__(self, "trace", False if self.engine in (None, "eager") else None)
        if entry.name == "python" and self.server is None:
            self._check_runs_as_is()
        if self.workers < 1 or self.threads < 1:
            raise UsageError(f"--workers and --threads must be >= 1, got {self.workers}, {self.threads}")
        from fasa.eval.backends import BACKENDS

        if self.backend not in BACKENDS:
            raise UsageError(f"--backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.address is not None and self.backend != "ray":
            raise UsageError("--address is for --backend ray")
        if self.max_episode_steps is not None:
            from fasa.envs.registry import horizon

            if not 1 <= self.max_episode_steps <= horizon(self.task):
                raise UsageError(
                    f"--max-episode-steps must be in [1, {horizon(self.task)}] (the task's horizon), "
                    f"got {self.max_episode_steps}"
                )
        check_modes(self.modes)
        from fasa.sampling.options import check_options

        check_options(self.engine, self.device)
        # --trace True is a compiled engine, --trace False the eager module: either may contradict --engine
        if self.engine is not None and self.trace is not None and self.trace == (self.engine == "eager"):
            raise UsageError(f"--trace {self.trace} and --engine {self.engine} disagree: give one of them")
        if self.policy_format == "lerobot" and self.device != "cpu":
            raise UsageError(f"--device {self.device}: a LeRobot policy is evaluated on the CPU here")
        self._check_timing(entry.name)

    def _check_timing(self, policy_format: str) -> None:
        """--delay and --execution, in one line each: a known execution, a delay of at least 0 that the policy's
        window holds (a fasa checkpoint's config.json says; another policy is checked when its episodes start)."""
        from fasa.request import NEUTRAL, check_timing, delay_limit

        check_timing(self.delay, self.execution)
        if {"delay": self.delay, "execution": self.execution} == NEUTRAL:
            return
        if policy_format == "lerobot":
            raise UsageError("--delay/--execution: a LeRobot policy runs in its own episode loop, synchronously")
        if policy_format != "fasa" or self.server is not None or self.delay == 0:
            return
        config = self.policy_dir / "config.json"
        try:
            c = json.loads(config.read_text())["config"]
            window = (int(c["pred_horizon"]), int(c["obs_horizon"]), int(c["act_horizon"]))
        except (OSError, ValueError, KeyError, TypeError):
            return  # a missing or unreadable checkpoint is named where the run loads it
        limit = min(delay_limit(*window), window[2])
        where = f"{self.policy_dir}: pred_horizon {window[0]} - (obs_horizon {window[1]} - 1) - act_horizon {window[2]}"
        check_timing(self.delay, self.execution, limit, where)

    def timing(self) -> dict:
        """What each job records of the timing: delay and execution where they are not 0 and sync (a run of
        today's timing keeps its job dicts, run.json and resumes as they were)."""
        from fasa.request import timing_fields

        return timing_fields(self.delay, self.execution)

    @property
    def engine_choice(self) -> str | None:
        """The engine asked for (None: a new run's default, or what a resumed run recorded)."""
        if self.engine is not None:
            return self.engine
        return None if self.trace is None else ("traced" if self.trace else "eager")

    def _check_runs_as_is(self) -> None:
        """--policy-format python: another engine only through the policy's use_engine."""
        from fasa.policies.formats import runs_as_is

        if runs_as_is(str(self.policy)):
            if self.engine not in (None, "eager") or self.trace or self.device != "cpu":
                raise UsageError(
                    f"--engine/--trace/--device: {self.policy} has no use_engine; it runs as it is (eager, here)"
                )
            object.__setattr__(self, "trace", False)

    def _check_server_options(self) -> None:
        """--server, without connecting (a sweep's --dry-run parses its commands): what can be checked here."""
        from fasa.serve.client import api_key_or_env

        if not self.server.startswith(("ws://", "wss://")):
            raise UsageError(f"--server must start with ws:// or wss://, got {self.server!r}")
        if self.policy_format != "fasa" or self.backend != "process":
            raise UsageError("--server runs the server's policy on --backend process (no --policy-format, no ray)")
        if not self.server_timeout > 0:
            raise UsageError(f"--server-timeout must be > 0 seconds, got {self.server_timeout}")
        object.__setattr__(self, "api_key", api_key_or_env(self.api_key))

    def resolve_server(self) -> dict:
        """--server: read the server's metadata map once (when the run starts) and take its sampler, K and mode;
        a UsageError names what disagrees with the request. Returns the map."""
        from fasa.envs.registry import suite_of
        from fasa.serve.client import WebsocketClientPolicy
        from fasa.serve.protocol import one_line

        if self.served is not None:
            return self.served
        url = self.server
        try:
            client = WebsocketClientPolicy(url, api_key=self.api_key, connect_timeout=10.0, timeout=10.0)
        except Exception as error:
            raise UsageError(one_line(f"--server {url}: cannot connect ({type(error).__name__}: {error})")) from None
        meta = client.get_server_metadata()
        client.close()
        if not isinstance(meta, dict) or meta.get("server") != "fasa":
            raise UsageError(f"--server {url}: not a fasa serve (its first message is no fasa metadata map)")
        for option, asked, served in (
            ("--sampler", self.sampler, meta["sampler"]),
            ("--base-steps", self.base_steps, meta["base_steps"]),
        ):
            if asked is not None and asked != served:
                raise UsageError(
                    f"{option} {asked}: the server at {url} samples with {meta['sampler']} K={meta['base_steps']}"
                )
        if getattr(self, "_modes_given", True) and tuple(self.modes) != (meta["mode"],):
            raise UsageError(
                f"--modes {' '.join(self.modes)}: the server at {url} serves one mode, {meta['mode']} "
                "(start one server per mode, or leave --modes out to run the server's)"
            )
        object.__setattr__(self, "sampler", meta["sampler"])
        object.__setattr__(self, "base_steps", meta["base_steps"])
        object.__setattr__(self, "modes", (meta["mode"],))  # left out: the server's mode is the run's, recorded
        trained_on = meta.get("task")
        if trained_on is not None and trained_on not in (self.task, suite_of(self.task)):
            raise UsageError(f"--server {url} serves a policy for {trained_on}, not {self.task} (pass its --task)")
        object.__setattr__(self, "_served", meta)
        return meta

    @property
    def served(self) -> dict | None:
        """--server: the server's metadata map (its policy, mode, sampler, K, FASA config, engine, weights)."""
        return getattr(self, "_served", None)

    @property
    def out_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        return Path("runs/eval") / f"{self.task}-{self.sampler}-{self.base_steps}"

    @property
    def policy_dir(self) -> Path:
        from fasa.envs.registry import suite_of
        from fasa.paths import default_policy_dir, find_policy

        if self.policy is not None:
            return Path(self.policy)
        suite = suite_of(self.task)  # a Meta-World task's policy may be its suite's multi-task one
        if find_policy(self.task) is None and suite is not None and find_policy(suite) is not None:
            return find_policy(suite)
        return default_policy_dir(self.task)

    def request(self) -> dict:
        """What run.json records of the request; a resumed run must repeat it."""
        request = {
            "task": self.task,
            "policy": str(self.policy_dir),
            "sampler": self.sampler,
            "base_steps": self.base_steps,
            "episodes": self.episodes,
            "seed": self.seed,
            "modes": list(self.modes),
            "max_episode_steps": self.max_episode_steps,
        }
        if self.policy_format != "fasa":  # runs of the project's own checkpoints keep their run.json as it was
            request["policy_format"] = self.policy_format
        if self.device != "cpu":  # a CPU run's run.json stays as it was; a GPU's episodes are not a CPU's
            request["device"] = self.device
        request.update(self.timing())  # a delayed run's episodes are not a synchronous one's
        if self.server is not None:  # the server's policy (by name), not a folder here; its URL may change
            request["policy"] = self.served["policy"]
            request["through_server"] = True
        else:
            digests = schedule_digests(self.modes)
            if digests:  # a schedule's path names a file that may change; its digest names what ran
                request["schedule_sha256"] = digests
        return request


EvalArgs.__doc__ = (EvalArgs.__doc__ or "").rstrip() + "\n\nModes (--modes): " + help_text() + "."


__all__ = ["DEFAULT_MODES", "POLICY_FORMATS", "SERVER_REPLY_TIMEOUT_S", "EvalArgs", "schedule_digests"]
