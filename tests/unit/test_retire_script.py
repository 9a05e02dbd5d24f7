"""scripts/retire.py in a throwaway git repository: what measured the retired weights moves to legacy/, nothing
else does, the manifest and the golden fixture follow, and the staged checkpoint takes the shipped name."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "retire.py"


def write(path: Path, text: str | bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())


def run_json(policy: str, weights: str | None = None) -> str:
    return json.dumps({"policy": policy} | ({"weights": weights} if weights else {}))


@pytest.fixture
def repo(tmp_path):
    from fasa.io import weights_digest

    write(tmp_path / "checkpoints/T-dit/model.safetensors", b"old weights")
    manifest = {
        "baseline": {"results": "results/baseline/T-dit-dpm-5/summary.json"},
        "training_log": "results/recipe/T-dit-train/train_log.jsonl",
    }
    write(tmp_path / "checkpoints/T-dit/manifest.json", json.dumps(manifest))
    write(tmp_path / "checkpoints/retrain/T-dit/model.safetensors", b"new weights")
    write(tmp_path / "checkpoints/retrain/T-dit/manifest.json", json.dumps({"baseline": {}}))
    write(tmp_path / "checkpoints/T-flow/model.safetensors", b"another policy")
    old = weights_digest(tmp_path / "checkpoints/T-dit")
    write(tmp_path / "results/baseline/T-dit-dpm-5/summary.json", run_json("checkpoints/T-dit"))
    write(tmp_path / "results/eval/T-dit-dpm-5/run.json", run_json("checkpoints/T-dit", old))
    write(tmp_path / "results/eval/T-dit-dpm-5/summary.json", run_json("checkpoints/T-dit", old))
    write(
        tmp_path / "results/calibrate/T-dit-dpm-5/calibration.json",
        json.dumps({"args": {"policy": "checkpoints/T-dit"}}),
    )
    # the same name, other weights (a run of the staged ones under the shipped name): it stays
    write(tmp_path / "results/eval/T-dit-later/run.json", run_json("checkpoints/T-dit", "sha256:0000000000000000"))
    write(tmp_path / "results/eval/T-flow/run.json", run_json("checkpoints/T-flow"))
    write(tmp_path / "results/classes/train/T-dit/train_log.jsonl", "{}\n")
    write(tmp_path / "results/recipe/T-dit-train/train_log.jsonl", "{}\n")  # named by the manifest alone
    # a tune folder: its run.json records other weights, its summary none; the folder is the run.json's
    write(tmp_path / "results/tune/T-dit-new/run.json", run_json("checkpoints/T-dit", "sha256:1111111111111111"))
    write(tmp_path / "results/tune/T-dit-new/summary.json", run_json("checkpoints/T-dit"))
    # the retired weights measured while they were staged, under the staging path: they are its results too
    write(tmp_path / "results/recipe/T-dit-dpm-5/run.json", run_json("checkpoints/retrain/T-dit", old))
    # a checkpoint whose name extends the retired one's keeps its fixture entries
    golden_extra = {"T-dit-x/eager/a": np.zeros(1)}
    write(tmp_path / "docs/page.md", "see `results/eval/T-dit-dpm-5`\n")
    golden = {"T-dit/eager/a": np.arange(3.0), "T-flow/eager/a": np.ones(2), **golden_extra}
    index = {"T-dit": "w1", "T-flow": "w2"}
    fixture = tmp_path / "tests/fixtures/shipped_actions.npz"
    fixture.parent.mkdir(parents=True)
    np.savez_compressed(fixture, weights=np.array(json.dumps(index)), environment=np.array(json.dumps(index)), **golden)
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(["git", "add", "-A"], cwd=tmp_path, check=True)
    return tmp_path


def retire(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=repo, capture_output=True, text=True)


def test_retire_moves_what_measured_the_weights_and_promotes_the_staged_ones(repo):
    done = retire(repo, "T-dit")
    assert done.returncode == 0, done.stderr
    legacy = repo / "legacy"
    for moved in (
        "baseline/T-dit-dpm-5",
        "eval/T-dit-dpm-5",
        "calibrate/T-dit-dpm-5",
        "classes/train/T-dit",
        "recipe/T-dit-train",
        "recipe/T-dit-dpm-5",
    ):
        assert (legacy / "results" / moved).is_dir() and not (repo / "results" / moved).exists(), moved
    for kept in ("eval/T-dit-later", "eval/T-flow", "tune/T-dit-new"):
        assert (repo / "results" / kept).is_dir() and not (legacy / "results" / kept).exists(), kept
    assert (legacy / "checkpoints/T-dit/model.safetensors").read_bytes() == b"old weights"
    assert (repo / "checkpoints/T-dit/model.safetensors").read_bytes() == b"new weights"
    assert not (repo / "checkpoints/retrain/T-dit").exists()
    manifest = json.loads((legacy / "checkpoints/T-dit/manifest.json").read_text())
    assert manifest["baseline"]["results"] == "legacy/results/baseline/T-dit-dpm-5/summary.json"
    assert manifest["training_log"] == "legacy/results/recipe/T-dit-train/train_log.jsonl"
    golden = np.load(repo / "tests/fixtures/shipped_actions.npz")
    assert set(golden.files) == {"weights", "environment", "legacy/T-dit/eager/a", "T-flow/eager/a", "T-dit-x/eager/a"}
    np.testing.assert_array_equal(golden["legacy/T-dit/eager/a"], np.arange(3.0))
    assert json.loads(str(golden["weights"])) == {"legacy/T-dit": "w1", "T-flow": "w2"}
    # the doc line naming a moved folder is reported for a hand edit; git sees moves, not deletions
    assert "docs/page.md:1" in done.stdout
    status = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True).stdout
    assert "legacy/results/eval/T-dit-dpm-5/run.json" in status


def tree(repo: Path) -> dict[Path, bytes]:
    return {p.relative_to(repo): p.read_bytes() for p in repo.rglob("*") if p.is_file() and ".git" not in p.parts}


def test_dry_run_changes_nothing_and_a_second_retire_is_refused(repo):
    before = tree(repo)
    dry = retire(repo, "T-dit", "--dry-run")
    assert dry.returncode == 0 and "results/eval/T-dit-dpm-5 -> legacy/results/eval/T-dit-dpm-5" in dry.stdout
    assert "baseline.results = legacy/results/baseline/T-dit-dpm-5/summary.json" in dry.stdout
    assert tree(repo) == before
    assert retire(repo, "T-dit").returncode == 0
    again = retire(repo, "T-dit")
    assert again.returncode != 0 and "legacy/checkpoints/T-dit exists already" in again.stderr
    missing = retire(repo, "T-none")
    assert missing.returncode != 0 and "no shipped checkpoint checkpoints/T-none" in missing.stderr


def test_a_replacement_staged_elsewhere_is_promoted_from_there(repo):
    subprocess.run(["git", "mv", "checkpoints/retrain", "checkpoints/retrain-long"], cwd=repo, check=True)
    done = retire(repo, "T-dit", "--staged", "checkpoints/retrain-long")
    assert done.returncode == 0, done.stderr
    assert (repo / "checkpoints/T-dit/model.safetensors").read_bytes() == b"new weights"
    assert not (repo / "checkpoints/retrain-long/T-dit").exists()


def test_nothing_moves_when_a_folder_to_move_is_not_tracked(repo):
    write(repo / "results/eval/T-dit-untracked/run.json", run_json("checkpoints/T-dit"))
    before = tree(repo)
    refused = retire(repo, "T-dit")
    assert refused.returncode != 0 and "results/eval/T-dit-untracked is not tracked" in refused.stderr
    assert tree(repo) == before


@pytest.fixture
def staged_repo(tmp_path):
    """A shipped checkpoint that was a staged retraining (checkpoints/retrain/T, results/recipe/retrain), its
    replacement staged in checkpoints/retrain-300 with a knee of its own."""
    from fasa.io import weights_digest

    def checkpoint(folder: str, weights: bytes, variant: str) -> str:
        write(tmp_path / folder / "model.safetensors", weights)
        baseline = {"baseline": {"results": f"results/recipe/{variant}/T-ddpm-100/summary.json"}}
        write(tmp_path / folder / "manifest.json", json.dumps(baseline))
        return weights_digest(tmp_path / folder)

    old = checkpoint("checkpoints/T", b"shipped weights", "retrain")
    new = checkpoint("checkpoints/retrain-300/T", b"better weights", "retrain-300")
    write(tmp_path / "results/recipe/retrain/T-ddpm-100/run.json", run_json("checkpoints/retrain/T", old))
    write(tmp_path / "results/recipe/retrain-300/T-ddpm-100/run.json", run_json("checkpoints/retrain-300/T", new))
    knee = json.dumps({"policy": "checkpoints/T", "weights": old, "note": "checkpoints/T-x"}, indent=2) + "\n"
    write(tmp_path / "results/knee/T-ddim-16/run.json", knee)
    write(tmp_path / "results/tune/T-ddim-16/run.json", run_json("checkpoints/T", old))
    write(tmp_path / "results/tune/validation/T-ddim-16/run.json", run_json("checkpoints/T", old))
    write(tmp_path / "results/recipe/retrain-300/T-knee-ddim-16/run.json", run_json("checkpoints/retrain-300/T", new))
    write(tmp_path / "tests/fixtures/shipped_actions.npz", b"")
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(["git", "add", "-A"], cwd=tmp_path, check=True)
    return tmp_path, old, new


def test_back_to_returns_the_replaced_retraining_to_its_staging_place_with_what_measured_it(staged_repo):
    repo, old, new = staged_repo
    before = tree(repo)
    dry = retire(repo, "T", "--staged", "checkpoints/retrain-300", "--back-to", "checkpoints/retrain", "--dry-run")
    assert dry.returncode == 0, dry.stderr
    assert tree(repo) == before
    done = retire(repo, "T", "--staged", "checkpoints/retrain-300", "--back-to", "checkpoints/retrain")
    assert done.returncode == 0, done.stderr
    assert (repo / "checkpoints/T/model.safetensors").read_bytes() == b"better weights"
    assert (repo / "checkpoints/retrain/T/model.safetensors").read_bytes() == b"shipped weights"
    assert not (repo / "checkpoints/retrain-300/T").exists()

    def record(path: str) -> dict:
        return json.loads((repo / path / "run.json").read_text())

    # what measured the replaced weights under the shipped name: beside its staging results, naming where it is
    for path in ("knee/T-ddim-16", "tune/T-ddim-16", "tune/validation/T-ddim-16"):
        kind, rest = path.rsplit("/T-", 1)
        moved = f"results/recipe/retrain/T-{kind.replace('/', '-')}-{rest}"
        assert record(moved)["policy"] == "checkpoints/retrain/T" and record(moved)["weights"] == old, moved
    # only the whole value changed: another string that starts with the name, and the layout, stay
    knee = (repo / "results/recipe/retrain/T-knee-ddim-16/run.json").read_text()
    assert knee == before[Path("results/knee/T-ddim-16/run.json")].decode().replace(
        '"checkpoints/T"', '"checkpoints/retrain/T"'
    )
    assert '"checkpoints/T-x"' in knee
    # the replacement's own knee takes the shipped place; the staging baselines stay where the recipe table reads
    assert record("results/knee/T-ddim-16") == {"policy": "checkpoints/T", "weights": new}
    assert not (repo / "results/recipe/retrain-300/T-knee-ddim-16").exists()
    for stays in ("results/recipe/retrain/T-ddpm-100", "results/recipe/retrain-300/T-ddpm-100"):
        assert (repo / stays / "run.json").read_bytes() == before[Path(stays) / "run.json"], stays
    assert "--write-golden T" in done.stdout
    # the knee that left the reproduction report gets a report of its own, beside it
    assert "fasa report results/recipe/retrain/T-knee-ddim-16 --out results/recipe/retrain/T-knee-report" in done.stdout


def test_back_to_refuses_a_checkpoint_that_was_not_staged_there(staged_repo):
    repo, _, _ = staged_repo
    before = tree(repo)
    refused = retire(repo, "T", "--staged", "checkpoints/retrain-300", "--back-to", "checkpoints/retrain-500")
    assert refused.returncode != 0 and "not under results/recipe/retrain-500/" in refused.stderr
    assert tree(repo) == before
