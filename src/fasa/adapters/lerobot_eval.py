"""A LeRobot-trained policy in the project's paired evaluation harness (``fasa eval --policy-format lerobot``).

The policy folder is what LeRobot saves (``.../checkpoints/STEP/pretrained_model``: config.json, model.safetensors,
the policy_preprocessor / policy_postprocessor JSON and safetensors). It is loaded with LeRobot's own
``DiffusionPolicy.from_pretrained`` and ``make_pre_post_processors`` with the sampler the evaluation names (LeRobot's
``noise_scheduler_type``: DDPM or DDIM, at ``num_inference_steps`` = K), and wrapped in
:class:`~fasa.adapters.lerobot.FASALeRobotPolicy` with each job's mode config. An episode then runs as
:func:`fasa.eval.rollout.run_episode` runs one: the same env seeds, the scene rebuilt at reset, success once, the same
noise seed per (episode, request) (``request_seed``; LeRobot draws its noise from torch's global generator, which is
seeded before every call with the index of the chunk it would start), and the same :class:`EpisodeRecord` per episode.

Each env step's flat ManiSkill3 state is split as ``fasa export-lerobot`` split the training frames
(:func:`fasa.adapters.lerobot_dataset.split_state`), goes through LeRobot's preprocessor (normalization) and
``select_action``, whose action goes through the postprocessor (unnormalization). FASA reads the normalized
``observation.state``: joint positions ``[0, 9)`` and velocities ``[9, 18)``.

``fasa_stats.json`` beside the policy (written by :func:`write_fasa_stats`) holds the MotionIndex median and std of
the demonstrations, computed through the same preprocessor, that ``fasa-plus`` centres on.

Runs in LeRobot's venv with ManiSkill3 (``make lerobot-sim``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fasa.adapters.lerobot_dataset import PANDA_JOINTS, PROPRIO_DIMS, split_state
from fasa.errors import UsageError

STATS_FILE = "fasa_stats.json"
SCHEDULERS = {"ddpm": "DDPM", "ddim": "DDIM"}
"""The project's sampler names -> LeRobot DiffusionConfig.noise_scheduler_type."""
JOINT_SLICE = slice(0, PANDA_JOINTS)
VELOCITY_SLICE = slice(PANDA_JOINTS, PROPRIO_DIMS)


def read_config(folder: Path) -> dict:
    """LeRobot's config.json of a saved policy (read without LeRobot), or a UsageError naming the folder."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        raise UsageError(f"{folder}: no LeRobot policy here (no config.json); pass LeRobot's pretrained_model folder")
    config = json.loads(path.read_text())
    if config.get("type") != "diffusion":
        raise UsageError(
            f"{folder}: a LeRobot {config.get('type')!r} policy; --policy-format lerobot evaluates diffusion"
        )
    if "observation.environment_state" not in config.get("input_features", {}):
        raise UsageError(f"{folder}: the policy takes no observation.environment_state (not a fasa export-lerobot one)")
    return config


def own_sampling(config: dict) -> tuple[str, int]:
    """The sampler and K the saved policy would run as LeRobot has it."""
    sampler = str(config.get("noise_scheduler_type", "DDPM")).lower()
    steps = config.get("num_inference_steps") or config.get("num_train_timesteps", 100)
    return sampler, int(steps)


def read_stats(folder: Path) -> dict | None:
    path = Path(folder) / STATS_FILE
    return json.loads(path.read_text()) if path.is_file() else None


@dataclass
class LeRobotSetup:
    policy: Any
    preprocessor: Any
    postprocessor: Any
    config: Any
    engine_name: str | None = None
    """What computes the U-Net's calls (fasa.sampling.engines); None: LeRobot's own module."""
    built: Any = None
    """The engine the first episode's wrapper built, which every later one reuses."""

    def use_engine(self, name: str | None, device: str = "cpu") -> None:
        """Run the U-Net's calls through fasa engine ``name`` (`fasa eval --policy-format lerobot --engine`)."""
        if device != "cpu":
            raise UsageError(f"--device {device}: a LeRobot policy is evaluated on the CPU here")
        self.engine_name, self.built = (None if name == "eager" else name), None

    @property
    def engine(self) -> str:
        """The engine that samples (what the episode lines record)."""
        if self.built is not None:
            return self.built.name
        return self.engine_name or "eager"


def load_policy(folder: Path, sampler: str, base_steps: int) -> LeRobotSetup:
    """LeRobot's DiffusionPolicy from ``folder`` with its noise scheduler set to ``sampler`` at K = ``base_steps``."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    if sampler not in SCHEDULERS:
        raise UsageError(f"--sampler {sampler}: a LeRobot DiffusionPolicy samples with {', '.join(SCHEDULERS)}")
    config = PreTrainedConfig.from_pretrained(str(folder))
    config.noise_scheduler_type = SCHEDULERS[sampler]
    config.num_inference_steps = int(base_steps)
    config.device = "cpu"
    policy = DiffusionPolicy.from_pretrained(str(folder), config=config)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(folder))
    return LeRobotSetup(policy, preprocessor, postprocessor, config)


def observation(state: np.ndarray) -> dict:
    """One flat env state as LeRobot's raw observation (the preprocessor adds the batch dim and normalizes)."""
    import torch

    proprio, env_state = split_state(state)
    return {
        "observation.state": torch.from_numpy(np.ascontiguousarray(proprio)),
        "observation.environment_state": torch.from_numpy(np.ascontiguousarray(env_state)),
    }


def wrap(setup: LeRobotSetup, config) -> Any:
    from fasa.adapters.lerobot import FASALeRobotPolicy

    engine = setup.built if setup.built is not None else setup.engine_name
    return FASALeRobotPolicy(
        setup.policy, config, joint_slice=JOINT_SLICE, velocity_slice=VELOCITY_SLICE, engine=engine
    )


def run_episode(setup: LeRobotSetup, config, env, seed: int, use_force: bool = True, stop_on_success: bool = True):
    """One episode of the LeRobot policy under FASA config ``config``; an :class:`fasa.eval.rollout.EpisodeRecord`."""
    import torch

    from fasa.episodes import EpisodeRecord, as_adapter, request_seed

    env = as_adapter(env, uses_images=False)
    policy = wrap(setup, config)
    frame = env.reset(seed)
    policy.reset()
    setup.preprocessor.reset()
    setup.postprocessor.reset()
    record = EpisodeRecord(seed=seed, success=False, env_steps=0)
    done = False
    while not done:
        sensed = env.force()
        chunks = len(policy.records)
        torch.manual_seed(request_seed(seed, chunks))  # the noise of the chunk this call may start
        with torch.inference_mode():
            batch = setup.preprocessor(observation(frame))
            action = policy.select_action(batch, force=sensed if use_force else None)
            action = setup.postprocessor(action)
        if len(policy.records) > chunks:  # this call started a chunk: one request
            chunk = policy.records[-1]
            record.add_request(chunk.decision, chunk.denoiser_calls, chunk.timing_ms, sensed, chunk.retried)
        step = env.step(action.detach().cpu().numpy().reshape(-1))
        frame = step.frame
        record.env_steps += 1
        record.success = record.success or step.success
        done = step.done or (stop_on_success and record.success)
    if setup.engine_name is not None and setup.built is None:
        setup.built = policy.built_engine  # exported and checked once per worker, not once per episode
    return record


def motion_stats(folder: Path, demos: Path, task: str = "PickCube-v1", n_action_steps: int | None = None) -> dict:
    """Median and std of FASA's MotionIndex over the demonstrations' requests, as the wrapper computes it.

    A request every ``n_action_steps`` frames (the policy's own), on ``observation.state`` normalized by the saved
    preprocessor; MotionIndex = |qvel| + |q_t - q_(previous request)| (``fasa.feedback.motion_index``).
    """
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from fasa.data.demos import demo_dir, load_demos
    from fasa.feedback import motion_index

    config = PreTrainedConfig.from_pretrained(str(folder))
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(folder))
    every = int(n_action_steps or config.n_action_steps)
    observations, _, _ = load_demos(demo_dir(demos, task))
    values = []
    with torch.inference_mode():
        for obs in observations:
            previous = None
            for t in range(0, len(obs) - 1, every):
                state = preprocessor(observation(obs[t]))["observation.state"].reshape(-1).double().numpy()
                qpos, qvel = state[JOINT_SLICE], state[VELOCITY_SLICE]
                values.append(motion_index(qpos, qvel, previous))
                previous = qpos
    return {
        "motion_median": float(np.median(values)),
        "motion_std": float(np.std(values)),
        "requests": len(values),
        "every": every,
        "demonstrations": len(observations),
        "source": str(demo_dir(demos, task)),
        "state": "observation.state after the policy's preprocessor; qpos [0, 9), qvel [9, 18)",
    }


def write_fasa_stats(folder: Path, demos: Path, task: str = "PickCube-v1") -> dict:
    stats = motion_stats(folder, demos, task)
    (Path(folder) / STATS_FILE).write_text(json.dumps(stats, indent=2) + "\n")
    return stats


def main(argv: list[str] | None = None) -> None:
    """``python -m fasa.adapters.lerobot_eval stats POLICY_DIR DEMOS [TASK]``: write POLICY_DIR/fasa_stats.json."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (3, 4) or args[0] != "stats":
        raise SystemExit("usage: python -m fasa.adapters.lerobot_eval stats POLICY_DIR DEMOS [TASK]")
    stats = write_fasa_stats(Path(args[1]), Path(args[2]), *args[3:])
    print(json.dumps(stats, indent=2))


if __name__ == "__main__":
    main()
