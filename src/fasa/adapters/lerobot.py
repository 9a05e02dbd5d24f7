"""FASA for LeRobot policies: LeRobot's own interface, FASA's step count per action chunk.

    from fasa.adapters.lerobot import FASALeRobotPolicy
    policy = FASALeRobotPolicy(DiffusionPolicy.from_pretrained(path))   # any supported LeRobot policy
    action = policy.select_action(batch, force=gripper_force)           # force=None without a sensor

The wrapper calls the policy's own ``select_action`` / ``predict_action_chunk``, so LeRobot's
observation and action queues (``n_obs_steps``, ``n_action_steps``) behave exactly as without it.
While such a call runs, it hooks the policy's inference at two points, and only when the policy
generates a new chunk do the hooks fire:

1. where the policy has just encoded the observation for this chunk, the hook takes FASA's visual
   feature from that output (no second encoder call), builds :class:`~fasa.feedback.Feedback` with
   the batch's ``observation.state`` (normalized by LeRobot's preprocessor) and the caller's force,
   asks the :class:`~fasa.controller.FASAController`, and sets the step count;
2. around the denoising, the hook counts denoiser calls and, should the chunk hold a NaN or inf,
   samples it once more at ``max_steps`` from the same noise (as :class:`fasa.FASARuntime`).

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
batch (the denoising is shared) and FASA sees the batch's signals concatenated.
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

from fasa.config import FASAConfig
from fasa.controller import Decision, FASAController
from fasa.feedback import Feedback

INSTALL_HINT = (
    "fasa.adapters.lerobot needs the lerobot package, which lives in its own venv: "
    "run `make lerobot` and use .venv-lerobot/bin/python"
)
STATE_KEY = "observation.state"
SUPPORTED = ("DiffusionPolicy", "SmolVLAPolicy", "PI0Policy", "PI05Policy")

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
    """Milliseconds in ``controller`` and in the whole chunk (``total``: encoding, deciding, denoising)."""


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().float().cpu().numpy().astype(np.float64)
    return np.asarray(value, dtype=np.float64)


def _finite(tensor: Any) -> bool:
    import torch

    return bool(torch.isfinite(tensor).all())


def _device(module: Any) -> Any:
    import torch

    parameter = next(iter(module.parameters()), None)
    return parameter.device if parameter is not None else torch.device("cpu")


def _rng_rewinder(device: Any) -> Callable[[], None]:
    """Put torch's global generator(s) back where they are now, so a retry draws the same noise."""
    import torch

    cpu = torch.get_rng_state()
    cuda = torch.cuda.get_rng_state(device) if device.type == "cuda" else None

    def rewind() -> None:
        torch.set_rng_state(cpu)
        if cuda is not None:
            torch.cuda.set_rng_state(cuda, device)

    return rewind


@contextlib.contextmanager
def _patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    """``obj.name = value`` as an instance attribute for the duration, then whatever was there before."""
    had = name in vars(obj)
    before = vars(obj).get(name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        if had:
            setattr(obj, name, before)
        else:
            delattr(obj, name)


@dataclass
class _Chunk:
    """The chunk in flight during one wrapper call."""

    start: float
    decision: Decision | None = None
    forced: int | None = None
    calls: int = 0
    controller_ms: float = 0.0


class _DeferredSteps:
    """A step count that pi0's ``sample_actions`` takes before the prefix is embedded, and reads after."""

    def __init__(self, driver: _FlowDriver) -> None:
        self.driver = driver

    def __index__(self) -> int:
        if self.driver.current is None:
            raise RuntimeError(
                "FASA's step count was read before the prefix was embedded: this LeRobot version's "
                "sample_actions differs from 0.4.x, which the adapter supports"
            )
        return self.driver.current

    __int__ = __index__

    def __rtruediv__(self, other: float) -> float:  # dt = -1.0 / num_steps
        return other / self.__index__()


def _condition_module(unet: Any) -> Any:
    """LeRobot's U-Net as FASA's engines call a denoiser: ``(sample, timestep, condition)``, all positional."""
    from torch import nn

    class GlobalConditionUnet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unet = unet

        def forward(self, sample: Any, timestep: Any, condition: Any) -> Any:
            return self.unet(sample, timestep, global_cond=condition)

    return GlobalConditionUnet().eval()


def _engine_unet(unet: Any, call: Callable[[Any, Any, Any], Any]) -> Any:
    """A stand-in for ``DiffusionModel.unet`` during a wrapper call: LeRobot's loop calls it, ``call`` computes.

    It holds LeRobot's ``unet`` as its child without calling it: LeRobot reads the model's device and dtype from
    its first parameter, which a state-only policy has nowhere else.
    """
    from torch import nn

    class EngineUnet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unet = unet

        def forward(self, sample: Any, timestep: Any, global_cond: Any = None) -> Any:
            return call(sample, timestep, global_cond)

    return EngineUnet()


class _DiffusionDriver:
    """LeRobot's DiffusionPolicy: ``policy.diffusion`` (a DiffusionModel)."""

    kind = "diffusion"
    where = "policy.diffusion.num_inference_steps"

    def __init__(self, policy: Any) -> None:
        self.model = policy.diffusion
        self.base_steps = int(self.model.num_inference_steps)
        self.max_supported = int(self.model.noise_scheduler.config.num_train_timesteps)
        self.state_dim = int(policy.config.robot_state_feature.shape[0])
        self.n_obs_steps = int(policy.config.n_obs_steps)
        self.sample_shape = (int(policy.config.horizon), int(policy.config.action_feature.shape[0]))
        self.device_module = self.model
        self.engine_name: str | None = None
        self.threads: int | None = None
        self.engine: Any = None
        """The fasa engine computing the U-Net's calls, built at the first chunk (the condition's width known then)."""

    def use_engine(self, name: str, threads: int | None) -> None:
        self.engine_name, self.threads, self.engine = name, threads, None

    def _engine(self, unet: Any, condition: Any) -> Any:
        """The engine over LeRobot's own ``unet`` (passed in: during a call ``model.unet`` is the stand-in)."""
        if self.engine is None:
            import torch

            from fasa.sampling.engines import DenoiserSignature, build_engine

            # LeRobot passes the timestep as a (B,) int64 tensor (torch.full(..., dtype=torch.long))
            signature = DenoiserSignature(self.sample_shape, int(condition.shape[-1]), torch.long)
            device = _device(self.model)
            self.engine = build_engine(
                self.engine_name, _condition_module(unet), signature, device=device.type, threads=self.threads
            )
        return self.engine

    def set_steps(self, steps: int) -> None:
        self.model.num_inference_steps = int(steps)

    def feature(self, condition: Any) -> Any:
        """The current observation step's part of the global condition, less the robot state."""
        per_step = condition.reshape(condition.shape[0], self.n_obs_steps, -1)
        return per_step[:, -1, self.state_dim :]

    def install(self, stack: contextlib.ExitStack, adapter: FASALeRobotPolicy) -> None:
        model = self.model
        prepare, sample = model._prepare_global_conditioning, model.conditional_sample

        def prepare_hook(batch: dict) -> Any:
            adapter._begin()
            condition = prepare(batch)
            adapter._decide(self.feature(condition))
            return condition

        def sample_hook(*args: Any, **kwargs: Any) -> Any:
            return adapter._sample(lambda: sample(*args, **kwargs))

        steps = model.num_inference_steps
        stack.callback(self.set_steps, steps)
        stack.enter_context(_patched(model, "_prepare_global_conditioning", prepare_hook))
        stack.enter_context(_patched(model, "conditional_sample", sample_hook))
        if self.engine_name is None:
            handle = model.unet.register_forward_hook(lambda module, inputs, output: adapter._count())
            stack.callback(handle.remove)
            return
        unet = model.unet

        def engine_call(sample: Any, timestep: Any, condition: Any) -> Any:
            adapter._count()
            return self._engine(unet, condition)(sample, timestep, condition)

        model.unet = _engine_unet(unet, engine_call)  # a submodule: nn.Module takes it into _modules, and gives it back
        stack.callback(setattr, model, "unet", unet)


class _FlowDriver:
    """LeRobot's flow-matching VLAs: SmolVLA (``policy.model``: VLAFlowMatching), pi0 and pi0.5 (PI0Pytorch...)."""

    def __init__(self, policy: Any, kind: str) -> None:
        self.kind = kind
        self.model = policy.model
        self.config = self.model.config
        if kind == "smolvla":
            self.backbone = self.model.vlm_with_expert
            self.where = "config.num_steps"
            self.base_steps = int(self.config.num_steps)
        else:
            self.backbone = self.model.paligemma_with_expert
            self.where = "sample_actions(num_steps=...)"
            self.base_steps = int(self.config.num_inference_steps)
        self.max_supported = None
        self.device_module = self.model
        self.current: int | None = None

    def set_steps(self, steps: int) -> None:
        self.current = int(steps)
        if self.kind == "smolvla":
            self.config.num_steps = int(steps)

    def install(self, stack: contextlib.ExitStack, adapter: FASALeRobotPolicy) -> None:
        import torch

        model, images = self.model, []
        embed_image, embed_prefix = self.backbone.embed_image, model.embed_prefix
        sample_actions, denoise_step = model.sample_actions, model.denoise_step

        def embed_image_hook(*args: Any, **kwargs: Any) -> Any:
            embedding = embed_image(*args, **kwargs)
            images.append(embedding)
            return embedding

        def embed_prefix_hook(*args: Any, **kwargs: Any) -> Any:
            images.clear()
            out = embed_prefix(*args, **kwargs)
            if images:  # (B, tokens, width) per camera -> (B, cameras * width)
                feature = torch.cat([image.float().mean(dim=1) for image in images], dim=-1)
            else:  # no camera: the valid prefix positions, pooled
                prefix, pad = out[0].float(), out[1].float().unsqueeze(-1)
                feature = (prefix * pad).sum(dim=1) / pad.sum(dim=1).clamp(min=1.0)
            adapter._decide(feature)
            return out

        def sample_hook(*args: Any, **kwargs: Any) -> Any:
            adapter._begin()
            self.current = None
            if self.kind != "smolvla":
                kwargs["num_steps"] = _DeferredSteps(self)
            return adapter._sample(lambda: sample_actions(*args, **kwargs))

        def denoise_hook(*args: Any, **kwargs: Any) -> Any:
            adapter._count()
            return denoise_step(*args, **kwargs)

        if self.kind == "smolvla":
            stack.callback(setattr, self.config, "num_steps", self.config.num_steps)
        stack.enter_context(_patched(self.backbone, "embed_image", embed_image_hook))
        stack.enter_context(_patched(model, "embed_prefix", embed_prefix_hook))
        stack.enter_context(_patched(model, "sample_actions", sample_hook))
        stack.enter_context(_patched(model, "denoise_step", denoise_hook))


def _driver_for(policy: Any) -> _DiffusionDriver | _FlowDriver:
    names = {cls.__name__ for cls in type(policy).__mro__}
    if "DiffusionPolicy" in names:
        return _DiffusionDriver(policy)
    if "SmolVLAPolicy" in names:
        return _FlowDriver(policy, "smolvla")
    if names & {"PI0Policy", "PI05Policy"}:
        return _FlowDriver(policy, "pi0")
    raise TypeError(
        f"{type(policy).__name__} is not a LeRobot policy FASA can drive (supported: {', '.join(SUPPORTED)})"
    )


class FASALeRobotPolicy:
    """A LeRobot policy whose every new action chunk runs at the step count FASA decides.

    ``config`` defaults to the paper's setting at the policy's own K (``mode`` sets its mode; with a
    config given, ``mode`` replaces the config's). ``joint_slice`` picks FASA's joint positions out of
    ``observation.state`` (default: all of it) and ``velocity_slice`` its joint velocities; without a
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
        driver = _driver_for(policy)
        if engine not in (None, "eager"):
            name = engine if isinstance(engine, str) else getattr(engine, "name", None)
            if isinstance(engine, str):
                from fasa.sampling.options import check_engine

                check_engine(engine)
            if not isinstance(driver, _DiffusionDriver):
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
        if config.probe_tau is not None:
            raise ValueError("FASAConfig.probe_tau: the denoiser-consistency probe is not offered for LeRobot policies")
        if driver.max_supported is not None and config.max_steps > driver.max_supported:
            raise ValueError(
                f"FASAConfig.max_steps={config.max_steps} exceeds the scheduler's num_train_timesteps="
                f"{driver.max_supported}"
            )
        self.policy = policy
        self.fasa_config = config
        self.controller = FASAController(config)
        self.joint_slice = slice(None) if joint_slice is None else joint_slice
        self.velocity_slice = velocity_slice
        self.state_key = state_key
        self.records: list[ChunkRecord] = []
        """Every chunk generated since the last reset, in order."""
        self._driver = driver
        self._pending: tuple[Any, Any] | None = None
        self._chunk: _Chunk | None = None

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
        self.controller.reset()
        self.records.clear()

    def select_action(self, batch: dict, force: Any = None, **kwargs: Any) -> Any:
        """LeRobot's ``select_action``; ``force`` (the gripper's contact force, or None) counts where a chunk starts."""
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
        if self._pending is not None:
            raise RuntimeError("FASALeRobotPolicy is not re-entrant: one call at a time")
        if self.state_key not in batch:
            raise ValueError(f"the batch has no {self.state_key!r}, which FASA's MotionIndex reads")
        self._pending = (batch[self.state_key], force)
        try:
            with contextlib.ExitStack() as stack:
                self._driver.install(stack, self)
                yield
        finally:
            self._pending = None
            self._chunk = None

    def _begin(self) -> _Chunk:
        if self._chunk is None:
            self._chunk = _Chunk(start=time.perf_counter())
        return self._chunk

    def _count(self) -> None:
        if self._chunk is not None:
            self._chunk.calls += 1

    def _feedback(self, feature: Any) -> Feedback:
        state, force = self._pending
        state = _numpy(state)
        if state.ndim == 1:
            state = state[None]
        if state.ndim != 2:
            raise ValueError(f"{self.state_key} must be (batch, dims), got shape {state.shape}")
        qpos = state[:, self.joint_slice].reshape(-1)
        # Without a velocity slice qvel is a zero: the MotionIndex is then the displacement since the last chunk.
        qvel = np.zeros(1) if self.velocity_slice is None else state[:, self.velocity_slice].reshape(-1)
        return Feedback(
            qpos=qpos,
            qvel=qvel,
            vision=_numpy(feature).reshape(-1),
            force=None if force is None else _numpy(force).reshape(-1),
        )

    def _decide(self, feature: Any) -> None:
        chunk = self._begin()
        if chunk.forced is not None:  # a flow policy's retry embeds its prefix again: no second decision
            self._driver.set_steps(chunk.forced)
            return
        start = time.perf_counter()
        chunk.decision = self.controller.step(self._feedback(feature))
        chunk.controller_ms = (time.perf_counter() - start) * 1e3
        self._driver.set_steps(chunk.decision.steps)

    def _sample(self, run: Callable[[], Any]) -> Any:
        chunk = self._begin()
        rewind = _rng_rewinder(_device(self._driver.device_module))
        chunk.calls = 0
        actions = run()
        if chunk.decision is None:
            raise RuntimeError(
                f"FASA's encoder hook did not fire before {type(self.policy).__name__} sampled: this LeRobot "
                "version computes its chunks differently from 0.4.x, which the adapter supports"
            )
        steps, retried = chunk.decision.steps, not _finite(actions)
        if retried:
            rewind()
            steps = chunk.forced = self.fasa_config.max_steps
            self._driver.set_steps(steps)
            chunk.calls = 0
            actions = run()
            if not _finite(actions):
                raise FloatingPointError(
                    f"chunk {len(self.records)} since reset sampled non-finite actions at {chunk.decision.steps} "
                    f"steps and again at the retry with max_steps={steps}"
                )
        total = (time.perf_counter() - chunk.start) * 1e3
        self.records.append(
            ChunkRecord(
                decision=chunk.decision,
                steps=steps,
                denoiser_calls=chunk.calls,
                retried=retried,
                timing_ms={"controller": chunk.controller_ms, "total": total},
            )
        )
        self._chunk = None
        return actions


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
        from fasa.tuning.schedule import check_weights, folder_sha256, module_sha256, read_schedule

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
