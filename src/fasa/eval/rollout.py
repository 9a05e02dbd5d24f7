"""Roll a FASA-driven policy through one episode of any simulator family and record every request.

The env is an :class:`~fasa.envs.base.EnvAdapter` (a ManiSkill3 gym env is wrapped in one), so
ManiSkill3 and Meta-World episodes run through the same code. What an episode shares with the other code
that runs one (its record, its request seeds, its reset) lives in :mod:`fasa.episodes`.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from fasa.episodes import EpisodeRecord, as_adapter, request_seed
from fasa.request import Guide, accepts_guide, check_timing, rtc_weights
from fasa.runtime import FASARuntime, policy_option


def _stack(frames, uses_images: bool):
    if not uses_images:
        return np.stack(frames)
    return {"state": np.stack([f[0] for f in frames]), "rgb": np.stack([f[1] for f in frames])}


ROLLOUT_VERSION = 2
"""How episodes are rolled out; run.json records it. 1 (runs without the field): one env
object reused across ``reset(seed=...)``, whose physics carried state from earlier episodes,
so an episode depended on what its worker ran before. 2: the scene is rebuilt at every reset,
so an episode is a function of (task, policy, mode, seed) alone. Meta-World episodes have been
such a function since their first version, so they are rollout 2 as well."""


def run_episode(
    runtime: FASARuntime,
    env,
    seed: int,
    use_force: bool = True,
    stop_on_success: bool = True,
    *,
    delay: int = 0,
    execution: str = "sync",
) -> EpisodeRecord:
    """One episode on env seed ``seed``; stops at the first success (success_once is then known).

    ``env``: an :class:`~fasa.envs.base.EnvAdapter`, or a ManiSkill3 gym env from ``make_env``. ``delay`` (control
    steps from a request to its chunk) and ``execution`` (sync, naive, rtc): the timing of :mod:`fasa.request`;
    at ``delay`` 0 every execution is the synchronous rollout, bit for bit. A delay the policy's window cannot hold,
    or rtc for a policy that cannot inpaint, is a one-line UsageError before the episode starts.
    """
    import torch

    check_timing(delay, execution)
    policy = runtime.policy
    horizon = policy_option(policy, "obs_horizon")  # FASAPolicy's optional members, with the harness's defaults
    uses_images = policy_option(policy, "uses_images")
    plan = _Plan.of(runtime, delay, execution)
    env = as_adapter(env, uses_images)
    first = env.reset(seed)
    frames = deque([first] * horizon, maxlen=horizon)
    runtime.reset()
    record = EpisodeRecord(seed=seed, success=False, env_steps=0)
    robot = _Robot(env, frames, record, stop_on_success)
    request = 0
    previous: np.ndarray | None = None  # the chunk running when the next request is made
    while not robot.done:
        sensed = env.force()  # recorded in every mode; the controller sees it only with use_force
        generator = torch.Generator().manual_seed(request_seed(seed, request))
        guide = plan.guide(previous)
        observation, force = _stack(frames, uses_images), sensed if use_force else None
        if guide is None:
            result = runtime.act(observation, force=force, generator=generator)
        else:
            result = runtime.act(observation, force=force, generator=generator, guide=guide)
        # denoiser calls behind the actions (probe calls included)
        record.add_request(result.decision, result.steps, result.timing_ms, sensed, result.retried, result.probe)
        chunk = np.asarray(result.actions)
        if request == 0:
            plan.learn(chunk)
        start, stop = plan.window(request, chunk)
        last = robot.last_policy_action
        if previous is not None and plan.overlaps:  # the previous chunk runs on while this one is computed
            meanwhile = previous[plan.every : plan.every + delay]
            robot.run_all(meanwhile)
            last = meanwhile[-1]
        elif delay:
            robot.hold(delay, "startup_steps" if request == 0 else "stall_steps")
        record.add_timing(delay, execution, *seam(last, chunk[start:stop]))
        robot.run_all(chunk[start:stop])
        previous = chunk
        request += 1
    return record


def seam(last: np.ndarray | None, actions: np.ndarray) -> tuple[float | None, float | None]:
    """(the seam jump, the within-chunk change) of a chunk whose executed part is ``actions``, after ``last``,
    the policy's action executed before it (None: the episode's first chunk, which has no seam).

    The seam jump is ``|a_0 - last|`` (Euclidean, over all action dims), the within-chunk change the mean
    ``|a_{j+1} - a_j|`` over the executed part: a seam no larger than the latter is as smooth as the chunk itself.
    Hold actions between the two chunks are left out: they are no policy's action.
    """
    change = float(np.mean(np.linalg.norm(np.diff(actions, axis=0), axis=1))) if len(actions) > 1 else None
    if last is None or not len(actions):
        return None, change
    return float(np.linalg.norm(np.asarray(actions[0]) - np.asarray(last))), change


class _Robot:
    """The env as a robot that executes actions: counts the episode's steps, success and stop."""

    def __init__(self, env, frames: deque, record: EpisodeRecord, stop_on_success: bool) -> None:
        self.env, self.frames, self.record, self.stop_on_success = env, frames, record, stop_on_success
        self.done = False
        self.last: np.ndarray | None = None
        """The action executed last (a hold included)."""
        self.last_policy_action: np.ndarray | None = None

    def run(self, action: np.ndarray) -> None:
        step = self.env.step(action)
        self.frames.append(step.frame)
        record = self.record
        record.env_steps += 1
        self.last = action
        if step.success:
            record.success = True
            if record.steps_to_success is None:
                record.steps_to_success = record.env_steps
        self.done = step.done or (self.stop_on_success and record.success)

    def run_all(self, actions: np.ndarray) -> None:
        """A chunk's actions in order, up to the episode's end."""
        for action in actions:
            if self.done:
                return
            self.run(action)
            self.last_policy_action = action

    def hold(self, steps: int, counter: str) -> None:
        """``steps`` hold actions (the env's), counted in the record's ``counter`` (startup or stall steps)."""
        for _ in range(steps):
            if self.done:
                return
            self.run(self.env.hold_action(self.last))
            setattr(self.record, counter, getattr(self.record, counter) + 1)


class _Plan:
    """Which actions of each chunk run, and what each request asks of its chunk (see :mod:`fasa.request`).

    ``every``: the steps between two requests after the first (a chunk's index at which the next request starts).
    A policy that takes a guide returns ``every`` + D actions (naive) or its whole window (rtc), so ``every`` is
    its ``act_horizon``; one that cannot (naive only) runs ``len(chunk) - D`` actions of each of its chunks.
    """

    def __init__(self, delay: int, execution: str, every: int | None, length: int | None, guided: bool) -> None:
        self.delay, self.execution, self.every, self.length, self.guided = delay, execution, every, length, guided
        self.overlaps = delay > 0 and execution != "sync"
        """The previous chunk runs on during a request's delay (naive and rtc at D > 0)."""

    @classmethod
    def of(cls, runtime: FASARuntime, delay: int, execution: str) -> _Plan:
        from fasa.errors import UsageError

        if delay == 0 or execution == "sync":
            return cls(delay, execution, None, None, False)
        policy = runtime.policy
        name = type(policy).__name__
        # a policy here inpaints through its generate; a server's (RemoteRuntime: no generate) by its guide_horizon
        generate = getattr(policy, "generate", None)
        window = getattr(policy, "guide_horizon", None)
        inpaints = accepts_guide(generate) if generate is not None else window is not None
        guided = accepts_guide(runtime.act) and inpaints
        if execution == "rtc" and not guided:
            raise UsageError(
                f"--execution rtc: {name} cannot inpaint (its generate, or the runtime's act, takes no guide); "
                "--execution naive runs it"
            )
        if not guided:  # naive on the chunks the policy returns, learned from the first
            return cls(delay, execution, None, None, False)
        shape = policy_option(policy, "action_shape")
        if shape is None:
            raise UsageError(
                f"--delay {delay} --execution {execution}: {name} states no action_shape (its act_horizon)"
            )
        every = int(shape[0])
        window = getattr(policy, "guide_horizon", None)
        if window is not None:
            limit = min(int(window) - every, every)
            where = f"{name}'s window of {window} actions from the newest observation, less act_horizon {every}"
            if limit < every:
                config = getattr(policy, "config", None)
                if config is not None and hasattr(config, "pred_horizon"):
                    where = (
                        f"{name}'s pred_horizon {config.pred_horizon} - (obs_horizon {config.obs_horizon} - 1) "
                        f"- act_horizon {every}"
                    )
            check_timing(delay, execution, limit, where)
        else:
            check_timing(delay, execution, every, f"{name}'s act_horizon {every}")
        length = every + delay if execution == "naive" or window is None else int(window)
        return cls(delay, execution, every, length, True)

    def learn(self, chunk: np.ndarray) -> None:
        """A policy without a guide: its chunk length fixes ``every`` (``len - D``, with D at most half of it)."""
        if not self.overlaps or self.guided:
            return
        length = len(chunk)
        check_timing(self.delay, self.execution, length // 2, f"half the policy's chunk of {length} actions")
        self.every = length - self.delay

    def guide(self, previous: np.ndarray | None) -> Guide | None:
        """What a request asks: nothing under sync or at D = 0 (today's request); its length under naive; and under
        rtc, from the second request on, the previous chunk's actions past ``every`` as the target, frozen over the
        D that run meanwhile and RTC's decaying weights over the rest."""
        if not self.guided:
            return None
        if self.execution == "rtc" and previous is not None:
            target = previous[self.every :]
            return Guide(self.length, target, rtc_weights(len(target), self.delay))
        return Guide(self.length)

    def window(self, request: int, chunk: np.ndarray) -> tuple[int, int]:
        """The indices of ``chunk`` that run from it: all it returns under sync; the first chunk of naive and rtc
        from index 0 (the robot held while it was computed) to ``every``, a later one from D (the steps that
        passed) to ``every`` (from there the next request's delay runs on it)."""
        if not self.overlaps:
            return 0, len(chunk)
        return (0 if request == 0 else self.delay), self.every
