"""Where FASA hooks a LeRobot policy's inference (LeRobot 0.4.x), one driver per policy family.

A driver installs its hooks on the policy for the duration of one wrapper call, as instance attributes that an
:class:`contextlib.ExitStack` removes again, and calls back into the wrapper's :class:`Chunks` at three points of a
new chunk: where the policy encodes the observation (``encoded``: the encoder step runs there, FASA decides from its
output), around the denoising (``sample``: the retry at max_steps), and at every denoiser forward (``count``).
How the wrapper turns these into FASA's request pipeline is :mod:`fasa.adapters.lerobot`'s business.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any, Protocol

SUPPORTED = ("DiffusionPolicy", "SmolVLAPolicy", "PI0Policy", "PI05Policy")


class Chunks(Protocol):
    """The wrapper's side of the hooks: what a driver calls while a wrapper call runs."""

    def start(self) -> None:
        """A chunk may begin here: its total time counts from the first call."""

    def encoded(self, encode: Callable[[], Any], feature: Callable[[Any], Any]) -> Any:
        """``encode()`` (LeRobot's encoder step) once, FASA's decision from ``feature(its output)``, and the step
        count set; returns the encoder step's output. A retry's encoding (a flow policy embeds its prefix again)
        decides nothing: it runs at the retry's step count."""

    def sample(self, run: Callable[[], Any]) -> Any:
        """``run()`` (LeRobot's denoising of this chunk), and once more at max_steps from the same noise should its
        chunk hold a NaN or inf; returns the chunk."""

    def count(self) -> None:
        """One denoiser forward ran."""


def device(module: Any) -> Any:
    import torch

    parameter = next(iter(module.parameters()), None)
    return parameter.device if parameter is not None else torch.device("cpu")


@contextlib.contextmanager
def patched(obj: Any, name: str, value: Any) -> Iterator[None]:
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


class _DeferredSteps:
    """A step count that pi0's ``sample_actions`` takes before the prefix is embedded, and reads after."""

    def __init__(self, driver: FlowDriver) -> None:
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


class DiffusionDriver:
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
            self.engine = build_engine(
                self.engine_name,
                _condition_module(unet),
                signature,
                device=device(self.model).type,
                threads=self.threads,
            )
        return self.engine

    def set_steps(self, steps: int) -> None:
        self.model.num_inference_steps = int(steps)

    def feature(self, condition: Any) -> Any:
        """The current observation step's part of the global condition, less the robot state."""
        per_step = condition.reshape(condition.shape[0], self.n_obs_steps, -1)
        return per_step[:, -1, self.state_dim :]

    def install(self, stack: contextlib.ExitStack, chunks: Chunks) -> None:
        model = self.model
        prepare, sample = model._prepare_global_conditioning, model.conditional_sample

        def prepare_hook(batch: dict) -> Any:
            chunks.start()
            return chunks.encoded(lambda: prepare(batch), self.feature)

        def sample_hook(*args: Any, **kwargs: Any) -> Any:
            return chunks.sample(lambda: sample(*args, **kwargs))

        steps = model.num_inference_steps
        stack.callback(self.set_steps, steps)
        stack.enter_context(patched(model, "_prepare_global_conditioning", prepare_hook))
        stack.enter_context(patched(model, "conditional_sample", sample_hook))
        if self.engine_name is None:
            handle = model.unet.register_forward_hook(lambda module, inputs, output: chunks.count())
            stack.callback(handle.remove)
            return
        unet = model.unet

        def engine_call(sample: Any, timestep: Any, condition: Any) -> Any:
            chunks.count()
            return self._engine(unet, condition)(sample, timestep, condition)

        model.unet = _engine_unet(unet, engine_call)  # a submodule: nn.Module takes it into _modules, and gives it back
        stack.callback(setattr, model, "unet", unet)


class FlowDriver:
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

    def install(self, stack: contextlib.ExitStack, chunks: Chunks) -> None:
        import torch

        model, images = self.model, []
        embed_image, embed_prefix = self.backbone.embed_image, model.embed_prefix
        sample_actions, denoise_step = model.sample_actions, model.denoise_step

        def embed_image_hook(*args: Any, **kwargs: Any) -> Any:
            embedding = embed_image(*args, **kwargs)
            images.append(embedding)
            return embedding

        def embed(*args: Any, **kwargs: Any) -> Any:
            images.clear()
            return embed_prefix(*args, **kwargs)

        def feature(out: Any) -> Any:
            if images:  # (B, tokens, width) per camera -> (B, cameras * width)
                return torch.cat([image.float().mean(dim=1) for image in images], dim=-1)
            prefix, pad = out[0].float(), out[1].float().unsqueeze(-1)  # no camera: the valid prefix positions, pooled
            return (prefix * pad).sum(dim=1) / pad.sum(dim=1).clamp(min=1.0)

        def embed_prefix_hook(*args: Any, **kwargs: Any) -> Any:
            return chunks.encoded(lambda: embed(*args, **kwargs), feature)

        def sample_hook(*args: Any, **kwargs: Any) -> Any:
            chunks.start()
            self.current = None
            if self.kind != "smolvla":
                kwargs["num_steps"] = _DeferredSteps(self)
            return chunks.sample(lambda: sample_actions(*args, **kwargs))

        def denoise_hook(*args: Any, **kwargs: Any) -> Any:
            chunks.count()
            return denoise_step(*args, **kwargs)

        if self.kind == "smolvla":
            stack.callback(setattr, self.config, "num_steps", self.config.num_steps)
        stack.enter_context(patched(self.backbone, "embed_image", embed_image_hook))
        stack.enter_context(patched(model, "embed_prefix", embed_prefix_hook))
        stack.enter_context(patched(model, "sample_actions", sample_hook))
        stack.enter_context(patched(model, "denoise_step", denoise_hook))


def driver_for(policy: Any) -> DiffusionDriver | FlowDriver:
    names = {cls.__name__ for cls in type(policy).__mro__}
    if "DiffusionPolicy" in names:
        return DiffusionDriver(policy)
    if "SmolVLAPolicy" in names:
        return FlowDriver(policy, "smolvla")
    if names & {"PI0Policy", "PI05Policy"}:
        return FlowDriver(policy, "pi0")
    raise TypeError(
        f"{type(policy).__name__} is not a LeRobot policy FASA can drive (supported: {', '.join(SUPPORTED)})"
    )
