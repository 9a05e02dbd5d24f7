"""`fasa calibrate`: candidate schedules against the full-K chunks on recorded observations."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fasa.cli import main
from fasa.errors import UsageError
from fasa.eval.calibrate import (
    CALIBRATION_FILE,
    PLOT_FILE,
    SAFE_TOLERANCE,
    CalibrateArgs,
    calibrate,
    load_recorded,
    recommend,
    request_observations,
    safe_end,
)

POLICY = Path(__file__).resolve().parents[2] / "checkpoints" / "PickCube-v1"
TASK = "PickCube-v1"
FILE = "motionplanning.state.pd_ee_delta_pos.physx_cpu.h5"


def write_recorded(folder: Path, episodes: list[tuple[int, np.ndarray]], env_id: str = TASK) -> Path:
    """A folder in the format `fasa data` writes: meta.json, the converted .h5 and its episode index."""
    import h5py

    folder.mkdir(parents=True)
    index = {"env_info": {"env_id": env_id}, "episodes": []}
    with h5py.File(folder / FILE, "w") as file:
        for i, (seed, obs) in enumerate(episodes):
            group = file.create_group(f"traj_{i}")
            group["obs"] = obs.astype(np.float32)
            group["actions"] = np.zeros((len(obs) - 1, 4), dtype=np.float32)
            index["episodes"].append({"episode_id": i, "episode_seed": seed, "success": True})
    (folder / FILE).with_suffix(".json").write_text(json.dumps(index))
    meta = {"request": {"env_id": env_id, "num_demos": len(episodes), "start_seed": 0, "obs_mode": "state"}}
    (folder / "meta.json").write_text(json.dumps({**meta, "file": FILE}))
    return folder


def policy_like_observations(length: int, seed: int) -> np.ndarray:
    """States around the shipped policy's training statistics, drifting like an episode."""
    from fasa.policies.diffusion_policy import DiffusionPolicy

    normalizer = DiffusionPolicy.load(POLICY).normalizer
    mean, std = normalizer.mean.numpy(), normalizer.std.numpy()
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(0, 0.1, (length, len(mean))), axis=0)
    return mean + std * walk


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """Two short episodes on demo seeds and one on an evaluation seed, which calibrate leaves out."""
    root = tmp_path_factory.mktemp("recorded")
    episodes = [(3, policy_like_observations(21, 0)), (7, policy_like_observations(13, 1))]
    episodes.append((1000, policy_like_observations(9, 2)))
    return write_recorded(root / TASK, episodes)


@pytest.fixture(scope="module")
def demos(tmp_path_factory, maniskill) -> Path:
    from fasa.data.demos import generate_demos

    return generate_demos(TASK, num_demos=2, root=tmp_path_factory.mktemp("demos"))


def check_result(result: dict, out: Path, full: str) -> None:
    """What every calibration holds: files, a zero-deviation K, and a recommendation the table confirms."""
    written = json.loads((out / CALIBRATION_FILE).read_text())
    assert written["recommended"] == result["recommended"]
    assert (out / PLOT_FILE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = written["candidates"]
    assert table[full]["deviation"] == {"mean": 0.0, "median": 0.0, "p95": 0.0}
    assert table[full]["mean_steps"] == result["base_steps"]
    assert written["noise_spread"]["mean"] > 0
    tolerance = written["tolerance"]
    under = {name: row for name, row in table.items() if row["relative"]["mean"] <= tolerance}
    assert {name for name, row in table.items() if row["within_tolerance"]} == set(under)
    fewest = min(row["mean_steps"] for row in under.values())
    assert written["range"]["fastest"]["mean_steps"] == fewest
    assert table[written["range"]["fastest"]["candidate"]]["mean_steps"] == fewest
    # the recommendation is the range's safe end: that static N and every slower one within the safe tolerance
    recommended = written["recommended"]
    assert {k: v for k, v in recommended.items() if k != "why"} == written["range"]["safe"]
    assert "fasa tune" in recommended["why"] and recommended["kind"] == "static"
    slower = [r for r in table.values() if r["kind"] == "static" and r["mean_steps"] >= recommended["mean_steps"]]
    assert all((r["relative_mean_ci95"] or [0, r["relative"]["mean"]])[1] <= SAFE_TOLERANCE for r in slower)
    for kind in ("static", "adaptive"):
        kept = [row["mean_steps"] for row in under.values() if row["kind"] == kind]
        best = written[f"best_{kind}"]
        assert (best is None) == (not kept)
        assert best is None or (best["mean_steps"] == min(kept) and best["kind"] == kind)
    for row in table.values():
        ratio = row["deviation"]["mean"] / written["noise_spread"]["mean"]
        assert row["relative"]["mean"] == pytest.approx(ratio)
        assert row["steps_range"][0] <= row["mean_steps"] <= row["steps_range"][1]
    assert "force-free" in written["force"]


def test_requests_stack_observations_as_the_rollout_does():
    obs = np.arange(20, dtype=np.float32)[:, None]  # 19 recorded actions
    stacks = list(request_observations(obs, obs_horizon=2, act_horizon=8))
    assert [s[:, 0].tolist() for s in stacks] == [[0, 0], [7, 8], [15, 16]]
    assert [s[:, 0].tolist() for s in request_observations(obs, 3, 8)][:2] == [[0, 0, 0], [6, 7, 8]]


@pytest.mark.slow
def test_the_recorded_episodes_keep_their_seeds(recorded):
    episodes, meta = load_recorded(recorded)
    assert [e.seed for e in episodes] == [3, 7, 1000]
    assert meta["env_id"] == TASK and episodes[0].observations.shape == (21, 42)


@pytest.mark.slow
def test_calibrate_on_recorded_observations(recorded, tmp_path):
    out = tmp_path / "out"
    args = CalibrateArgs(
        policy=POLICY,
        demos=recorded,
        base_steps=4,
        candidates=("static-1", "static-2", "static-4", "fasa-plus", "fasa-plus[min=3]"),
        out=out,
    )
    assert args.task == TASK  # from the folder's meta.json
    result = calibrate(args)
    check_result(result, out, "static-4")
    assert result["demos"]["seeds"] == [3, 7] and result["demos"]["left_out_eval_seeds"] == [1000]
    assert result["requests"] == 3 + 2  # 20 and 12 recorded actions, a request every 8
    assert result["candidates"]["fasa-plus[min=3]"]["steps_range"][0] >= 3
    assert result["recommended"]["kind"] in ("static", "adaptive")


@pytest.mark.slow
def test_recorded_episodes_of_another_task_are_refused(tmp_path):
    folder = write_recorded(tmp_path / "push", [(0, policy_like_observations(9, 0))], env_id="PushCube-v1")
    with pytest.raises(UsageError, match="trained on PickCube-v1"):
        calibrate(CalibrateArgs(policy=POLICY, demos=folder, base_steps=2, candidates=("static-1",), out=tmp_path))
    short = write_recorded(tmp_path / "short", [(0, policy_like_observations(9, 0)[:, :40])])
    with pytest.raises(UsageError, match=r"observations of \[40\] dims, the policy takes 42"):
        calibrate(CalibrateArgs(policy=POLICY, demos=short, base_steps=2, candidates=("static-1",), out=tmp_path))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"candidates": ("static-1", "turbo")}, "unknown mode 'turbo'"),
        ({"candidates": ("static-1", "static-1")}, "lists a schedule twice"),
        ({"candidates": ("static-match",)}, "not static-match"),
        ({"candidates": ()}, "at least one schedule"),
        ({"episodes": 0}, "--episodes must be >= 1, got self.episodes=0"),
        ({"tolerance": 0.0}, "--tolerance must be a finite number > 0"),
        ({"sampler": "heun"}, "--sampler must be one of"),
        ({"sampler": "euler"}, "is a ddpm policy, which samples with ddpm, ddim, dpm"),
        ({"base_steps": 0}, "--base-steps must be >= 1"),
        ({"policy": Path("/nonexistent/policy")}, "no policy checkpoint"),
    ],
)
@pytest.mark.slow
def test_bad_arguments_are_usage_errors(recorded, options, message):
    with pytest.raises(UsageError, match=re.escape(message)):
        CalibrateArgs(**{"policy": POLICY, "demos": recorded, **options})


def test_missing_demonstrations_say_how_to_make_them(tmp_path, capsys):
    with pytest.raises(UsageError, match=r"run `fasa data --tasks StackCube-v1` first"):
        CalibrateArgs(task="StackCube-v1", demos=Path("data/demos/StackCube-v1-nonexistent"))
    with pytest.raises(UsageError, match=rf"`fasa data --tasks PushCube-v1 --root {tmp_path}` first"):
        CalibrateArgs(demos=tmp_path / "PushCube-v1")
    with pytest.raises(SystemExit) as exit_info:
        main(["calibrate", "--demos", str(tmp_path / TASK), "--policy", str(POLICY)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fasa: error: no recorded episodes at") and len(err.splitlines()) == 1


def test_recommend_takes_the_fewest_steps_within_tolerance():
    def row(kind, steps, relative):
        return {
            "kind": kind,
            "mean_steps": steps,
            "relative": {"mean": relative},
            "deviation": {"mean": relative / 10},
            "relative_mean_ci95": None,
            "within_tolerance": relative <= 0.5,
            "config": {"max_steps": round(steps), "min_steps": 3},
        }

    table = {
        "static-3": row("static", 3.0, 0.9),
        "static-5": row("static", 5.0, 0.4),
        "static-4": row("static", 4.0, 0.45),
        "fasa-plus[min=3]": row("adaptive", 4.0, 0.3),
        "fasa-plus": row("adaptive", 2.5, 0.7),
    }
    best = recommend(table, 16)
    assert best["candidate"] == "fasa-plus[min=3]" and best["floor"] == 3  # ties at 4 steps: the smaller deviation
    assert best["step_ratio"] == 4.0
    assert recommend(table, 16, "static")["candidate"] == "static-4"
    assert recommend(table, 16, "static")["steps"] == 4
    assert recommend({"static-3": table["static-3"]}, 16) is None


def test_the_safe_end_needs_every_slower_static_within_the_safe_tolerance():
    def row(steps, upper):
        return {
            "kind": "static",
            "mean_steps": float(steps),
            "relative": {"mean": upper / 2},
            "deviation": {"mean": upper / 20},
            "relative_mean_ci95": [upper / 3, upper],
            "config": {"max_steps": steps},
        }

    tight, loose = SAFE_TOLERANCE / 2, SAFE_TOLERANCE * 2
    table = {f"static-{n}": row(n, tight) for n in (5, 8, 12, 16)} | {"static-4": row(4, loose)}
    assert safe_end(table, 16)["candidate"] == "static-5"
    table["static-12"] = row(12, loose)  # a slower schedule above the tolerance: the safe end moves past it
    assert safe_end(table, 16)["candidate"] == "static-16" and "keep the policy's K" in safe_end(table, 16)["note"]
    del table["static-16"]
    assert safe_end(table, 16)["candidate"] == "static-16"


def test_the_module_loads_no_torch():
    probe = "import sys, fasa.eval.calibrate; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


@pytest.mark.sim
def test_calibrate_on_real_demonstrations(demos, tmp_path):
    from fasa.data.demos import load_demos

    out = tmp_path / "out"
    candidates = ("static-1", "static-8", "static-16", "fasa-plus", "fasa-plus[min=3]")
    result = calibrate(CalibrateArgs(policy=POLICY, demos=demos, candidates=candidates, episodes=2, out=out))
    assert result["sampler"] == "ddim" and result["base_steps"] == 16
    check_result(result, out, "static-16")
    table = result["candidates"]
    assert table["static-1"]["deviation"]["mean"] > table["static-8"]["deviation"]["mean"] > 0
    observations, _, meta = load_demos(demos)
    assert result["demos"]["seeds"] == meta["planned_seeds"]
    assert result["requests"] == sum(len(range(0, len(o) - 1, 8)) for o in observations)


@pytest.mark.slow
def test_a_flow_policy_calibrates_with_euler_at_its_own_k(recorded, tmp_path):
    import torch

    from fasa.policies.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
    from fasa.train import TrainArgs

    torch.manual_seed(0)
    fields = TrainArgs(policy_class="flow", dit_width=16, dit_depth=1, dit_heads=2).policy_fields()
    DiffusionPolicy(DiffusionPolicyConfig(obs_dim=42, act_dim=4, **fields)).save(tmp_path / "flow")
    assert CalibrateArgs(policy=tmp_path / "flow", demos=recorded, sampler="euler").base_steps == 10
    with pytest.raises(UsageError, match="--sampler ddim: .* is a flow policy, which samples with euler"):
        CalibrateArgs(policy=tmp_path / "flow", demos=recorded)


@pytest.mark.slow
def test_a_probe_candidate_counts_the_calls_the_probe_makes(recorded):
    """The probe's replay is the runtime's: its chunk and its calls for each request's noise (the probe's two
    evaluations beside a count in [min, K])."""
    import torch

    from fasa.eval.calibrate.measure import load_recorded, measure
    from fasa.eval.rollout import request_seed
    from fasa.modes import mode_config
    from fasa.policies.formats import policy_format

    policy = policy_format("fasa").load(str(POLICY), "ddim", 8)
    episodes = load_recorded(recorded)[0][:1]
    config = mode_config("probe[min=3]", 8, None)
    trace = measure(policy, episodes, {"probe[min=3]": config}, progress=False).traces["probe[min=3]"]
    stacks = list(request_observations(episodes[0].observations, 2, 8))
    expected = []
    for request, stack in enumerate(stacks):
        generator = torch.Generator().manual_seed(request_seed(episodes[0].seed, request))
        _, outcome = policy.generate_probed(policy.encode(stack), config.probe_tau, 3, 8, generator)
        expected.append(outcome.calls)
    assert trace.steps == expected and len(expected) == 3
    assert expected != [8] * 3  # the probe chose, not the fixed K
    assert all(3 <= calls <= 8 + 2 for calls in expected)


def test_the_default_candidates_are_every_static_n_below_k_and_fasa_plus(recorded):
    from fasa.eval.calibrate import default_candidates

    args = CalibrateArgs(policy=POLICY, demos=recorded, base_steps=16)
    assert args.candidates == default_candidates(16)
    assert [c for c in args.candidates if c.startswith("static-")] == [f"static-{n}" for n in range(1, 16)]
    assert args.candidates[15:] == ("fasa-plus", "fasa-plus[min=3]", "fasa-plus[min=4]")
    assert default_candidates(4) == ("static-1", "static-2", "static-3", "fasa-plus", "fasa-plus[min=3]")
    given = CalibrateArgs(policy=POLICY, demos=recorded, base_steps=16, candidates=("static-2",))
    assert given.candidates == ("static-2",)
    # above 32 steps, every N to 32 and then the eighths of K: a DDPM K = 100 replay stays affordable
    ddpm = [int(c.removeprefix("static-")) for c in default_candidates(100) if c.startswith("static-")]
    assert ddpm == [*range(1, 33), 38, 50, 62, 75, 88]
    with pytest.raises(UsageError, match="K = 1 leaves no fewer steps"):
        CalibrateArgs(policy=POLICY, demos=recorded, base_steps=1)
