"""FASA for LeRobot policies: LeRobot's own interface, FASA's step count per action chunk.

    from fasa.adapters.lerobot import FASALeRobotPolicy
    policy = FASALeRobotPolicy(DiffusionPolicy.from_pretrained(path))   # any supported LeRobot policy
    action = policy.select_action(batch, force=gripper_force)           # force=None without a sensor

The wrapper calls the policy's own ``select_action`` / ``predict_action_chunk``, so LeRobot's
observation and action queues (``n_obs_steps``, ``n_action_steps``) behave exactly as without it.
While such a call runs, it hooks the policy's inference at two points (:mod:`fasa.adapters.lerobot_hooks`),
and only when the policy generates a new chunk do the hooks fire. Each chunk is one request of the wrapper's
:class:`~fasa.runtime.FASARuntime` (``wrapper.runtime``), so it is decided, checked, retried and timed as
``FASARuntime.act`` does a request, whose sampling LeRobot's own loop runs here:

1. where the policy encodes the observation for this chunk, the hook runs that encoder step as the request's
   encoder (:meth:`FASARuntime.begin <fasa.runtime.FASARuntime.begin>`): FASA's visual feature comes from its
   output (no second encoder call), the joint positions and velocities from the batch's ``observation.state``
   (normalized by LeRobot's preprocessor), the force from the caller, and the controller's decision sets the
   step count;
2. around the denoising, the hook counts denoiser calls and hands the chunk to the request
   (:meth:`PendingRequest.offer <fasa.request.PendingRequest.offer>`): should it hold a NaN or inf, LeRobot
   samples it once more at ``max_steps`` from the same noise (torch's global generators rewound), and a second
   bad chunk raises FloatingPointError naming the chunk.

Per class (LeRobot 0.4.x):

- ``DiffusionPolicy``: the feature is the output of ``DiffusionModel._prepare_global_conditioning``
  for the current observation step, less its robot-state part (the image features, and the
  environment state where the policy has one); the step count is ``policy.diffusion.num_inference_steps``,
  which ``conditional_sample`` passes to its DDPM or DDIM scheduler's ``set_timesteps`` (LeRobot copies
  ``config.num_inference_steps`` there at construction: changing the config afterwards does nothing).
- ``SmolVLAPolicy``: the feature is the VLM's image tokens, mean-pooled per camera, computed in
  ``VLAFlowMatching.embed_prefix``; the step count is ``config.num_steps``, which ``sample_actions``
  reads after the prefix is embedded.
- ``PI0Policy`` / ``PI05Policy``: the same feature (``embed_image`` of the PaliGemma backbone inside
  ``embed_prefix``); ``sample_actions`` resolves ``num_steps`` before it embeds the prefix, so the wrapper
  passes a step count that is filled in when the prefix is embedded, and used by the Euler loop.

The hooks are instance attributes that exist only while a wrapper call runs; outside it the policy
is untouched (``policy.select_action`` directly runs LeRobot's own step count). One wrapper follows
one robot: it is not thread-safe. With a batch of several observations, one decision covers the whole
batch (the denoising is shared) and FASA sees the batch's signals concatenated (a force too: pass the
batch's forces as one 1-D vector).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fasa.adapters.lerobot_hooks import SUPPORTED, Chunks, DiffusionDriver, FlowDriver, device, driver_for
from fasa.config import FASAConfig
from fasa.controller import Decision, FASAController
from fasa.probe import check_probe_host
from fasa.runtime import Encoding, FASARuntime, PendingRequest

INSTALL_HINT = (
    "fasa.adapters.lerobot needs the lerobot package, which lives in its own venv: "
    "run `make lerobot` and use .venv-lerobot/bin/python"
)
STATE_KEY = "observation.state"

Index = slice | Sequence[int]


def _require_lerobot() -> None:
    try:
        import lerobot  # noqa: F401
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error


@dataclass(frozen=True)
class ChunkRecord:
    """One action chunk the wrapped policy generated, and how."""

    decision: Decision
    """FASA's decision for this chunk (``fallback=True`` where the feedback was invalid)."""
    steps: int
    """The step count the policy's denoising ran at: ``decision.steps``, or ``max_steps`` after a retry."""
    denoiser_calls: int
    """Denoiser forwards counted during the chunk's (last) sampling: U-Net calls, or flow ``denoise_step`` calls."""
    retried: bool = False
    """True when the first sampling held a NaN or inf and the chunk comes from the retry at ``max_steps``."""
    timing_ms: dict[str, float] = field(default_factory=dict)
    """Milliseconds in the chunk's ``encode`` (LeRobot's encoder step), ``controller``, ``denoise``, ``retry`` (0
    without one) and the whole chunk (``total``), as :attr:`fasa.request.ActionResult.timing_ms`."""


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().float().cpu().numpy().astype(np.float64)
    return np.asarray(value, dtype=np.float64)


def _rng_rewinder(where: Any) -> Callable[[], None]:
    """Put torch's global generator(s) back where they are now, so a retry draws the same noise."""
    import torch

    cpu = torch.get_rng_state()
    cuda = torch.cuda.get_rng_state(where) if where.type == "cuda" else None

    def rewind() -> None:
        torch.set_rng_state(cpu)
        if cuda is not None:
            torch.cuda.set_rng_state(cuda, where)

    return rewind


class _HookedEncoder:
    """The FASAPolicy a wrapper's runtime drives. Its observation is the encoder step the hook holds, as a function
    returning the request's :class:`~fasa.policy_protocol.Encoding`; LeRobot's own loop samples, so nothing calls
    ``generate``."""

    def __init__(self, base_steps: int) -> None:
        self.base_steps = base_steps

    def encode(self, observation: Callable[[], Encoding]) -> Encoding:
        if not callable(observation):  # runtime.act called from outside: no encoder step is held
            raise TypeError(_NOT_ACT)
        return observation()

    def generate(self, encoding: Encoding, num_steps: int, generator: Any = None) -> np.ndarray:
        raise TypeError(_NOT_ACT)


_NOT_ACT = (
    "a FASALeRobotPolicy's chunks are sampled by LeRobot's own loop: call its select_action or "
    "predict_action_chunk, not runtime.act"
)


class _Call(Chunks):
    """One wrapper call, the hooks' :class:`~fasa.adapters.lerobot_hooks.Chunks`: the batch's state and the
    caller's force, and the chunk the call generates, as a request of the wrapper's runtime."""

    def __init__(self, wrapper: FASALeRobotPolicy, state: Any, force: Any) -> None:
        self.wrapper, self.state, self.force = wrapper, state, force
        self.started: float | None = None
        self.pending: PendingRequest | None = None
        self.calls = 0

    def start(self) -> None:
        if self.started is None:
            self.started = time.perf_counter()

    def count(self) -> None:
        self.calls += 1

    def encoded(self, encode: Callable[[], Any], feature: Callable[[Any], Any]) -> Any:
        driver = self.wrapper._driver
        if self.pending is not None:  # a flow policy's retry embeds its prefix again: no second decision
            output = encode()
            driver.set_steps(self.pending.steps)
            return output
        self.start()

        def encoding() -> Encoding:
            output = encode()
            qpos, qvel = self.wrapper._proprio(self.state)
            return Encoding(condition=output, qpos=qpos, qvel=qvel, vision=_numpy(feature(output)).reshape(-1))

        force = None if self.force is None else _numpy(self.force)  # its shape is the runtime's to check
        self.pending = self.wrapper.runtime.begin(encoding, force, started=self.started)
        driver.set_steps(self.pending.steps)
        return self.pending.encoding.condition

    def sample(self, run: Callable[[], Any]) -> Any:
        self.start()
        driver = self.wrapper._driver
        rewind = _rng_rewinder(device(driver.device_module))
        self.calls = 0
        actions = run()
        pending = self.pending
        if pending is None:
            raise RuntimeError(
                f"FASA's encoder hook did not fire before {type(self.wrapper.policy).__name__} sampled: this LeRobot "
                "version computes its chunks differently from 0.4.x, which the adapter supports"
            )
        result = pending.offer(actions)
        if result is None:  # NaN or inf: the request's retry, at max_steps from the noise the first sampling drew
            rewind()
            driver.set_steps(pending.steps)
            self.calls = 0
            result = pending.offer(run())
        self.wrapper.records.append(
            ChunkRecord(
                decision=result.decision,
                steps=result.steps,
                denoiser_calls=self.calls,
                retried=result.retried,
                timing_ms=result.timing_ms,
            )
        )
        self.started, self.pending = None, None
        return result.actions


class FASALeRobotPolicy:
    """A LeRobot policy whose every new action chunk runs at the step count FASA decides.

    ``config`` defaults to the paper's setting at the policy's own K (``mode`` sets its mode; with a
    config given, ``mode`` replaces the config's). ``joint_slice`` picks FASA's joint positions out of
    ``observation.state`` (default: all of it) and ``velocity_slice`` its joint velocities (as many); without a
    velocity slice qvel is zero, so the MotionIndex is the state's displacement since the previous chunk,
    ||q_t - q_t-1||. ``engine`` (DiffusionPolicy only): what computes the U-Net's calls, a name of
    :mod:`fasa.sampling.engines` (onnxruntime, openvino, traced, auto; default LeRobot's own module, eager),
    built at the first chunk and falling back to torch with one line where it cannot be had, or an engine another
    wrapper of the same policy built (``wrapper.built_engine``); ``threads`` its intra-op threads. Other
    attributes (``config``, ``eval``, ``to``, ...) are the policy's.
    """

    def __init__(
        self,
        policy: Any,
        config: FASAConfig | None = None,
        *,
        mode: str | None = None,
        joint_slice: Index | None = None,
        velocity_slice: Index | None = None,
        state_key: str = STATE_KEY,
        engine: Any = None,
        threads: int | None = None,
    ) -> None:
        _require_lerobot()
        driver = driver_for(policy)
        if engine not in (None, "eager"):
            name = engine if isinstance(engine, str) else getattr(engine, "name", None)
            if isinstance(engine, str):
                from fasa.sampling.options import check_engine

                check_engine(engine)
            if not isinstance(driver, DiffusionDriver):
                raise ValueError(f"engine={name!r}: only a DiffusionPolicy's U-Net runs through fasa's engines")
            driver.use_engine(name, threads)
            if not isinstance(engine, str):  # one another wrapper of the same policy built: reused, not rebuilt
                driver.engine = engine
        base = driver.base_steps
        if config is None:
            config = FASAConfig(base_steps=base, mode=mode or "full")
        elif mode is not None:
            config = dataclasses.replace(config, mode=mode)
        if config.base_steps != base:
            raise ValueError(
                f"FASAConfig.base_steps={config.base_steps} differs from the policy's K={base} ({driver.where})"
            )
        check_probe_host(config, "FASAConfig.probe_tau", "the LeRobot wrapper")
        if driver.max_supported is not None and config.max_steps > driver.max_supported:
            raise ValueError(
                f"FASAConfig.max_steps={config.max_steps} exceeds the scheduler's num_train_timesteps="
                f"{driver.max_supported}"
            )
        self.policy = policy
        self.fasa_config = config
        self.runtime = FASARuntime(_HookedEncoder(base), config, request_name="chunk")
        """Decides, checks, retries and times each chunk as one request (errors call it "chunk N since reset")."""
        self.joint_slice = slice(None) if joint_slice is None else joint_slice
        self.velocity_slice = velocity_slice
        self.state_key = state_key
        self.records: list[ChunkRecord] = []
        """Every chunk generated since the last reset, in order."""
        self._driver: DiffusionDriver | FlowDriver = driver
        self._call: _Call | None = None

    # ---- LeRobot's interface ----

    @property
    def kind(self) -> str:
        """``diffusion``, ``smolvla`` or ``pi0`` (pi0 and pi0.5)."""
        return self._driver.kind

    @property
    def base_steps(self) -> int:
        """K, the policy's own step count."""
        return self._driver.base_steps

    @property
    def controller(self) -> FASAController:
        """The runtime's controller, which follows the episode."""
        return self.runtime.controller

    @property
    def engine(self) -> str:
        """What computes the denoiser calls: ``eager`` (LeRobot's module), or the fasa engine running (once built)."""
        built = getattr(self._driver, "engine", None)
        if built is not None:
            return built.name
        return getattr(self._driver, "engine_name", None) or "eager"

    @property
    def built_engine(self) -> Any:
        """The fasa engine computing the U-Net's calls once the first chunk built it (None before, or eager)."""
        return getattr(self._driver, "engine", None)

    @property
    def last(self) -> ChunkRecord | None:
        """The most recent chunk (None before the first)."""
        return self.records[-1] if self.records else None

    def reset(self) -> None:
        """LeRobot's reset (queues cleared), and FASA's: call at every episode start."""
        self.policy.reset()
        self.runtime.reset()
        self.records.clear()

    def select_action(self, batch: dict, force: Any = None, **kwargs: Any) -> Any:
        """LeRobot's ``select_action``; ``force`` (the gripper's contact force, 3 numbers per contact, or None)
        counts where a chunk starts."""
        with self._armed(batch, force):
            return self.policy.select_action(batch, **kwargs)

    def predict_action_chunk(self, batch: dict, force: Any = None, **kwargs: Any) -> Any:
        """LeRobot's ``predict_action_chunk`` at FASA's step count."""
        with self._armed(batch, force):
            return self.policy.predict_action_chunk(batch, **kwargs)

    def __getattr__(self, name: str) -> Any:
        if name in ("policy", "_driver"):  # not set yet: no recursion
            raise AttributeError(name)
        return getattr(self.policy, name)

    # ---- the hooks' side ----

    @contextlib.contextmanager
    def _armed(self, batch: dict, force: Any) -> Iterator[None]:
        if self._call is not None:
            raise RuntimeError("FASALeRobotPolicy is not re-entrant: one call at a time")
        if self.state_key not in batch:
            raise ValueError(f"the batch has no {self.state_key!r}, which FASA's MotionIndex reads")
        self._call = _Call(self, batch[self.state_key], force)
        try:
            with contextlib.ExitStack() as stack:
                self._driver.install(stack, self._call)
                yield
        finally:
            self._call = None

    def _proprio(self, state: Any) -> tuple[np.ndarray, np.ndarray]:
        """FASA's joint positions and velocities from the batch's state (a batch's rows concatenated)."""
        state = _numpy(state)
        if state.ndim == 1:
            state = state[None]
        if state.ndim != 2:
            raise ValueError(f"{self.state_key} must be (batch, dims), got shape {state.shape}")
        qpos = state[:, self.joint_slice].reshape(-1)
        # Without a velocity slice qvel is zero: the MotionIndex is then the displacement since the last chunk.
        qvel = np.zeros_like(qpos) if self.velocity_slice is None else state[:, self.velocity_slice].reshape(-1)
        return qpos, qvel


def wrap(
    policy: Any,
    config: FASAConfig | None = None,
    *,
    schedule: str | Path | None = None,
    force: bool = False,
    weights: str | Path | None = None,
    **options: Any,
) -> FASALeRobotPolicy:
    """``FASALeRobotPolicy(policy, config, **options)``.

    ``schedule``: a schedule.json of `fasa tune`, whose configuration replaces ``config``. One tuned for other
    weights is refused (a one-line UsageError naming both) unless ``force``; the policy's weights are identified
    from its ``state_dict``, or from ``weights`` (its pretrained_model folder) where given.
    """
    if schedule is not None:
        from fasa.schedule_file import check_weights, folder_sha256, module_sha256, read_schedule

        if config is not None:
            raise ValueError("wrap: give config or schedule, not both")
        tuned = read_schedule(schedule)
        if not force:
            if weights is not None:
                digest, label = folder_sha256(weights), str(weights)
            else:
                digest, label = module_sha256(policy), f"the {type(policy).__name__} given"
            check_weights(tuned, digest, label)
        config = tuned.config
    return FASALeRobotPolicy(policy, config, **options)


__all__ = ["INSTALL_HINT", "ChunkRecord", "FASALeRobotPolicy", "SUPPORTED", "wrap"]
