"""The default policy folder is found from a checkout, the working directory or $FASA_CHECKPOINTS."""

import shutil
from pathlib import Path

from fasa.paths import checkpoint_roots, default_policy_dir, find_policy

REPO = Path(__file__).resolve().parents[2]


def _fake_policy(root: Path, name: str) -> Path:
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "model.safetensors").write_bytes(b"x")
    return folder


def test_the_environment_variable_comes_first(tmp_path, monkeypatch):
    folder = _fake_policy(tmp_path / "elsewhere", "PickCube-v1")
    monkeypatch.setenv("FASA_CHECKPOINTS", str(tmp_path / "elsewhere"))
    assert find_policy("PickCube-v1") == folder


def test_the_working_directory_serves_an_installed_package(tmp_path, monkeypatch):
    # what a non-editable install sees: no checkout above the package, a clone as working directory
    monkeypatch.delenv("FASA_CHECKPOINTS", raising=False)
    monkeypatch.chdir(tmp_path)
    folder = _fake_policy(tmp_path / "checkpoints", "PushCube-v1")
    assert find_policy("PushCube-v1").resolve() == folder.resolve()


def test_the_checkout_is_found_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.delenv("FASA_CHECKPOINTS", raising=False)
    monkeypatch.chdir(tmp_path)
    assert REPO / "checkpoints" in checkpoint_roots()
    assert find_policy("PickCube-v1") == REPO / "checkpoints" / "PickCube-v1"


def test_a_missing_policy_gives_a_path_to_report(tmp_path, monkeypatch):
    monkeypatch.delenv("FASA_CHECKPOINTS", raising=False)
    monkeypatch.chdir(tmp_path)
    assert find_policy("Nope-v1") is None
    assert default_policy_dir("Nope-v1") == Path("checkpoints") / "Nope-v1"


def test_an_installed_copy_of_the_package_finds_the_working_directory(tmp_path):
    # copy the module where an installed package would be (no pyproject.toml two folders up)
    import importlib.util

    site = tmp_path / "site-packages" / "fasa"
    site.mkdir(parents=True)
    shutil.copy(REPO / "src" / "fasa" / "paths.py", site / "paths.py")
    spec = importlib.util.spec_from_file_location("installed_paths", site / "paths.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    roots = module.checkpoint_roots()
    assert Path("checkpoints") in roots and REPO / "checkpoints" not in roots
