"""Asynchronous execution over the wire: a request's ``prefix`` and ``delay`` (fasa.serve.protocol), the batcher's
inpainted lanes beside plain ones (fasa.serve.batching), a real in-process `fasa serve` of the shipped PickCube
U-Net answering each request as FASARuntime.act(..., guide=...) does, openpi's client unaffected, and the client's
asynchronous robot loop (fasa.serve.client.AsyncRobotLoop) at wall-clock rate."""

import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets")
torch = pytest.importorskip("torch")

from fasa.errors import UsageError  # noqa: E402
from fasa.request import Guide, rtc_weights  # noqa: E402
from fasa.runtime import FASARuntime  # noqa: E402
from fasa.sampling import DiffusersSampler, FlowMatchingSampler, make_scheduler  # noqa: E402
from fasa.serve.batching import ContinuousBatch, kernel_for  # noqa: E402
from fasa.serve.client import AsyncRobotLoop, RemoteRuntime, WebsocketClientPolicy  # noqa: E402
from fasa.serve.loadtest import load_episodes  # noqa: E402
from fasa.serve.protocol import ArraySpec, GuideSpec, ProtocolError, RequestSpec, validate_request  # noqa: E402
from fasa.serve.server import PolicyServer, PolicyService, ServerThread, load_service  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "checkpoints" / "PickCube-v1"
RECORDING = ROOT / "results" / "serve" / "episodes" / "PickCube-v1.npz"
TIMEOUT = 60
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

# -- the batcher: inpainted lanes beside plain ones ------------------------------------------------------------
SHAPE, COND = (12, 3), 5


class Toy(torch.nn.Module):
    """A small timestep- and condition-dependent denoiser that mixes across the sample."""

    def __init__(self) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.mix, self.proj = torch.randn(3, 3, generator=gen) * 0.3, torch.randn(COND, 3, generator=gen) * 0.3

    def forward(self, x, t, cond):
        t = torch.as_tensor(t, dtype=torch.float32).reshape(-1).expand(x.shape[0])
        return torch.tanh(x @ self.mix + (cond @ self.proj)[:, None, :] + 0.01 * t[:, None, None]) * 0.8


SAMPLERS = {
    "ddim": lambda: DiffusersSampler(make_scheduler("ddim", num_train_timesteps=100, clip_sample=True)),
    "dpm": lambda: DiffusersSampler(make_scheduler("dpm", num_train_timesteps=100, prediction_type="epsilon")),
    "ddpm": lambda: DiffusersSampler(make_scheduler("ddpm", num_train_timesteps=100, clip_sample=True)),
    "euler": FlowMatchingSampler,
}


def _known(seed):
    """A prefix over the first 5 indices and RTC's weights (2 frozen), as a policy's inpainting makes them."""
    gen = torch.Generator().manual_seed(seed)
    prefix = torch.zeros(1, *SHAPE)
    prefix[0, :5] = torch.rand(5, SHAPE[1], generator=gen) * 1.6 - 0.8
    mask = torch.zeros(SHAPE[0])
    mask[:5] = torch.as_tensor(rtc_weights(5, 2), dtype=torch.float32)
    return {"prefix": prefix, "mask": mask}


@pytest.mark.parametrize("name", list(SAMPLERS))
def test_a_lane_with_a_prefix_gives_the_samplers_own_inpainted_sample_alone_and_beside_plain_lanes(name):
    sampler, denoiser = SAMPLERS[name](), Toy()
    conditions = [torch.randn(1, COND, generator=torch.Generator().manual_seed(k)) for k in range(4)]
    steps, guided = [6, 3, 6, 9], [True, False, True, False]

    def alone(k):
        known = _known(k) if guided[k] else {}
        generator = torch.Generator().manual_seed(k)
        return sampler.sample(denoiser, (1, *SHAPE), steps[k], condition=conditions[k], generator=generator, **known)

    kernel = kernel_for(sampler)
    single = ContinuousBatch(denoiser, kernel, SHAPE)
    lane = single.add(conditions[0], steps[0], torch.Generator().manual_seed(0), **_known(0))
    while single.lanes:
        single.iterate()
    assert torch.equal(lane.sample, alone(0))  # the sampler's own arithmetic, bit for bit
    batch = ContinuousBatch(denoiser, kernel, SHAPE)
    lanes = [
        batch.add(conditions[k], steps[k], torch.Generator().manual_seed(k), **(_known(k) if guided[k] else {}))
        for k in range(4)
    ]
    while batch.lanes:
        batch.iterate()
    for k, lane in enumerate(lanes):  # each its own sample, its prefix or none, in shared denoiser calls
        assert (lane.sample - alone(k)).abs().max() <= 1e-5
    assert batch.calls == max(steps)


# -- the protocol ------------------------------------------------------------------------------------------------
SPEC = RequestSpec(observation={"state": ArraySpec((2, 42), "float32")}, guide=GuideSpec(4, 8, 15))
PLAIN = RequestSpec(observation={"state": ArraySpec((2, 42), "float32")})
STATE = {"state": np.zeros((2, 42), np.float32)}


def _error(message, spec=SPEC) -> str:
    with pytest.raises(ProtocolError) as info:
        validate_request(message, spec)
    assert "\n" not in str(info.value)
    return str(info.value)


def test_prefix_and_delay_are_validated_in_one_line_each():
    good = validate_request(STATE | {"delay": 3, "prefix": np.ones((7, 4), np.float32)}, SPEC)
    assert good.delay == 3 and good.prefix.shape == (7, 4) and good.prefix.flags.writeable
    assert validate_request(STATE | {"delay": np.int64(0)}, SPEC).delay == 0
    plain = validate_request(STATE, SPEC)
    assert plain.delay is None and plain.prefix is None
    prefix = np.ones((7, 4), np.float32)
    for message, expected in [
        (STATE | {"prefix": prefix}, "prefix: needs delay"),
        (STATE | {"delay": 8}, "delay: must be in [0, 7] control steps (the policy's window of 15 actions less"),
        (STATE | {"delay": -1}, "delay: must be in [0, 7]"),
        (STATE | {"delay": 2.0}, "delay: expected an integer of control steps, got float"),
        (STATE | {"delay": True}, "got bool"),
        (STATE | {"delay": 3, "prefix": np.ones((7, 3), np.float32)}, "prefix: expected a float32 or float64 array"),
        (STATE | {"delay": 3, "prefix": np.ones((16, 4), np.float32)}, "with 1 <= n <= 15"),
        (STATE | {"delay": 3, "prefix": np.ones((7, 4), np.int32)}, "got int32 array of shape [7, 4]"),
        (STATE | {"delay": 3, "prefix": np.full((7, 4), np.nan, np.float32)}, "prefix: holds nan"),
        (STATE | {"delay": 3, "prefix": np.full((7, 4), 1e9)}, "prefix: holds 1e+09 at index [0, 0]"),
        (STATE | {"delay": 5, "prefix": np.ones((4, 4), np.float32)}, "delay: 5 exceeds the prefix's 4 actions"),
        (STATE | {"prompt": "x"}, "optionally ['force', 'reset', 'seed', 'prefix', 'delay']"),
    ]:
        assert expected in _error(message), expected
    assert "prefix: this policy cannot inpaint" in _error(STATE | {"delay": 1, "prefix": prefix}, PLAIN)
    assert "delay: this policy cannot inpaint" in _error(STATE | {"delay": 1}, PLAIN)
    assert "optionally ['force', 'reset', 'seed']" in _error(STATE | {"prompt": "x"}, PLAIN)  # as before


# -- a real server -----------------------------------------------------------------------------------------------
class Without:
    """The shipped policy with some members hidden: ``batching`` (the server's unbatched path) or ``inpainting``
    (a batching policy whose guided requests cannot join the batch)."""

    def __init__(self, policy, hidden):
        self.__dict__.update(_policy=policy, _hidden=hidden)

    def __getattr__(self, name):
        if name in self._hidden:
            raise AttributeError(name)
        return getattr(self._policy, name)


class NoGuide(Without):
    """The shipped policy whose generate takes no guide: it cannot inpaint."""

    def generate(self, encoding, num_steps, generator=None):
        return self._policy.generate(encoding, num_steps, generator)


@pytest.fixture(scope="module")
def episodes():
    return load_episodes(RECORDING)[0]


@pytest.fixture(scope="module")
def servers():
    """The shipped U-Net (DDIM K = 4) behind four servers: batched, unbatched, batched without batched inpainting,
    and one whose policy cannot inpaint."""
    torch.set_num_threads(1)
    service = load_service(str(POLICY), sampler="ddim", base_steps=4, mode="fasa", max_batch=8, warm_up=False)
    policy = service.policy

    def other(wrapped):
        options = {"name": "PickCube-v1", "mode": "fasa", "sampler": "ddim", "use_force": service.use_force}
        return PolicyService(wrapped, service.config, max_batch=8, **options)

    services = {
        "batched": service,
        "unbatched": other(Without(policy, {"batching"})),
        "whole": other(Without(policy, {"inpainting"})),
        "none": other(NoGuide(policy, ())),
    }
    assert services["unbatched"].batch is None and not services["whole"].batched_guides
    assert service.batched_guides
    threads = {name: ServerThread(PolicyServer(s)) for name, s in services.items()}
    yield {name: (threads[name], services[name]) for name in services}
    for name in services:
        threads[name].close()
        services[name].close()


def _client(server) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(server.url, connect_timeout=TIMEOUT, timeout=TIMEOUT)


def _in_process(service, state, force, seed, guide=None):
    """A request at an episode's start through FASARuntime.act, the same seed: what the server must answer."""
    runtime = FASARuntime(service.policy, service.config)
    runtime.reset()
    generator = torch.Generator().manual_seed(seed)
    if guide is None:
        return runtime.act(state, force=force, generator=generator)
    return runtime.act(state, force=force, generator=generator, guide=guide)


def _request(episode, i, **extra):
    return {"state": episode.state[i], "force": episode.force[i], "reset": True, "seed": 7000 + i} | extra


def _prefix(service, episode):
    """The part of a whole-window chunk past act_horizon: what the executor sends as the next request's prefix."""
    window = _in_process(service, episode.state[0], episode.force[0], 1, Guide(15)).actions
    return np.ascontiguousarray(window[8:], dtype=np.float32)


@pytest.mark.parametrize("name", ["batched", "unbatched", "whole"])
def test_a_guided_request_is_answered_as_the_runtime_acts_with_its_guide_bit_for_bit(servers, episodes, name):
    server, service = servers[name]
    episode = episodes[0]
    prefix = _prefix(service, episode)
    client = _client(server)
    meta = client.get_server_metadata()
    assert (meta["guide_horizon"], meta["delay_limit"]) == (15, 7) and "prefix" in meta["optional"]
    reply = client.infer(_request(episode, 1, delay=3, prefix=prefix))
    guide = Guide(15, prefix, rtc_weights(7, 3))
    want = _in_process(service, episode.state[1], episode.force[1], 7001, guide)
    assert reply["actions"].shape == (15, 4) and np.array_equal(reply["actions"], want.actions)
    assert reply["fasa"]["guide"] == {"delay": 3, "prefix": 7, "length": 15}
    assert np.abs(reply["actions"][:3] - prefix[:3]).max() <= 1e-6  # the frozen actions are the prefix's
    window = client.infer(_request(episode, 1, delay=2))  # a delay alone: the whole window, nothing inpainted
    plain = _in_process(service, episode.state[1], episode.force[1], 7001)
    assert window["actions"].shape == (15, 4) and np.array_equal(window["actions"][:8], plain.actions)
    # RemoteRuntime sends a guide as prefix and delay and gets the same chunk
    remote = RemoteRuntime(client)
    assert remote.policy.guide_horizon == 15 and remote.policy.action_shape == (8, 4)
    result = remote.act(episode.state[1], episode.force[1], torch.Generator().manual_seed(7001), guide=guide)
    assert np.array_equal(result.actions, want.actions)
    client.close()


def test_openpis_client_without_the_new_fields_gets_what_it_got_before(servers, episodes):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy as OpenpiClient

    server, service = servers["batched"]
    episode = episodes[1]
    client = OpenpiClient(server.url)
    for i in range(3):
        reply = client.infer(_request(episode, i))
        want = _in_process(service, episode.state[i], episode.force[i], 7000 + i)
        assert reply["actions"].shape == (8, 4) and np.array_equal(reply["actions"], want.actions)
        assert "guide" not in reply["fasa"] and set(reply) == {"actions", "fasa", "server_timing"}
        assert reply["fasa"]["steps"] == want.steps and reply["fasa"]["s_min"] == want.decision.s_min


def test_lanes_with_and_without_a_prefix_share_batches_and_each_gets_its_own_chunk(servers, episodes):
    server, service = servers["batched"]
    chosen = episodes[:4]
    prefix = _prefix(service, chosen[0])
    rounds = 4
    barrier = threading.Barrier(len(chosen))
    replies: dict[int, list] = {}

    def extra(k):
        return {"delay": 2 + k // 2, "prefix": prefix} if k % 2 == 0 else {}

    def robot(k: int) -> None:
        client = _client(server)
        got = []
        for i in range(rounds):
            barrier.wait(TIMEOUT)  # all four at once, each round, so that they meet in the batch
            got.append(client.infer(_request(chosen[k], i, **extra(k))))
        replies[k] = got
        client.close()

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(len(chosen))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(TIMEOUT)
    assert sorted(replies) == list(range(len(chosen)))
    shared = 0
    for k, episode in enumerate(chosen):
        fields = extra(k)
        guide = Guide(15, prefix, rtc_weights(7, fields["delay"])) if fields else None
        for i, reply in enumerate(replies[k]):
            want = _in_process(service, episode.state[i], episode.force[i], 7000 + i, guide)
            assert reply["actions"].shape == want.actions.shape == ((15, 4) if guide else (8, 4))
            assert np.abs(reply["actions"] - want.actions).max() <= 1e-5
            shared += reply["server_timing"]["batch_max"] > 1
    assert shared  # guided and plain requests did share denoiser calls


def test_bad_guide_fields_get_one_line_errors_and_the_connection_keeps_serving(servers, episodes):
    from fasa.serve.client import ServerError

    server, _ = servers["batched"]
    client = _client(server)
    with pytest.raises(ServerError, match=r"delay: must be in \[0, 7\]"):
        client.infer(_request(episodes[0], 0, delay=9))
    with pytest.raises(ServerError, match="prefix: needs delay"):
        client.infer(_request(episodes[0], 0, prefix=np.zeros((7, 4), np.float32)))
    assert client.infer(_request(episodes[0], 0))["actions"].shape == (8, 4)
    client.close()
    none, _ = servers["none"]
    client = _client(none)
    assert client.get_server_metadata()["guide_horizon"] is None
    with pytest.raises(ServerError, match="delay: this policy cannot inpaint"):
        client.infer(_request(episodes[0], 0, delay=1))
    assert client.infer(_request(episodes[0], 0))["actions"].shape == (8, 4)
    remote = RemoteRuntime(client)
    with pytest.raises(UsageError, match="cannot inpaint"):
        remote.act(episodes[0].state[0], guide=Guide(15))
    client.close()


def test_remote_runtime_sends_rtc_weights_only(servers, episodes):
    server, _ = servers["batched"]
    client = _client(server)
    remote = RemoteRuntime(client)
    target = np.zeros((7, 4), np.float32)
    with pytest.raises(UsageError, match="RTC's weights only"):
        remote.act(episodes[0].state[0], guide=Guide(15, target, np.full(7, 0.5)))
    with pytest.raises(UsageError, match="exceeds the server's window of 15"):
        remote.act(episodes[0].state[0], guide=Guide(16))
    client.close()


def test_the_async_robot_loop_runs_the_server_at_20_hz_and_its_chunks_keep_what_ran(servers, episodes):
    """A robot whose state plays back a recorded episode: zero stalls, each guided chunk's frozen actions are those
    the chunk before had at the same steps, and every chunk came inpainted from the server."""
    server, _ = servers["batched"]
    episode = episodes[2]
    client = _client(server)
    executed = []

    def observe():
        i = min(len(executed), len(episode.state) - 1)
        return episode.state[i], episode.force[i]

    def apply(action):
        executed.append(np.array(action))
        return False

    hold = np.zeros(4, np.float32)
    with AsyncRobotLoop(client, 0.05, hold=lambda last: hold, seed=lambda request: 500 + request) as loop:
        loop.warm_up(episode.state[0], episode.force[0])
        loop.runtime.replies.clear()
        stats = loop.run_episode(observe, apply, max_ticks=40)
    assert not loop.executor.alive
    client.close()
    assert stats.ticks == 40 and stats.stalls == 0 and len(executed) == 40
    replies = loop.runtime.replies
    records = [r for r in stats.requests if r.arrived is not None]
    assert len(records) >= 3 and [r["fasa"]["seed"] for r in replies[:3]] == [500, 501, 502]
    for before, reply, record in zip(replies, replies[1:], records[1:], strict=False):
        d = record.delay
        assert reply["fasa"]["guide"] == {"delay": d, "prefix": 7, "length": 15}
        assert np.abs(reply["actions"][:d] - before["actions"][8 : 8 + d]).max() <= 1e-5
