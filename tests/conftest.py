import os
from pathlib import Path

import pytest

SIM = Path(__file__).parent / "sim"
"""tests/sim: every test there runs a simulator, so it is marked sim whatever its file says (`make test-fast` runs
`-m "not sim"`); a simulator test elsewhere carries @pytest.mark.sim itself."""


@pytest.hookimpl(tryfirst=True)  # before pytest's own -m selection, which reads the marks
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.is_relative_to(SIM):
            item.add_marker(pytest.mark.sim)


@pytest.fixture(scope="session")
def maniskill():
    """Skip a simulator test only where no Vulkan device exists; in CI (FASA_REQUIRE_SIM=1) fail instead."""
    from fasa.envs.vulkan import vulkan_problem

    problem = vulkan_problem()
    if problem:
        if os.environ.get("FASA_REQUIRE_SIM"):
            pytest.fail(f"FASA_REQUIRE_SIM is set but {problem}")
        pytest.skip(problem)
    return True


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread per test process: two threads fight any other job for this machine's two cores."""
    try:
        import torch
    except ImportError:  # the numpy-only parts are tested without torch too
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def metaworld():
    """Skip a Meta-World test where the package is missing (`pip install fasa[metaworld]`); in CI fail instead."""
    try:
        import metaworld as package  # noqa: F401
    except ImportError as error:
        if os.environ.get("FASA_REQUIRE_SIM"):
            pytest.fail(f"FASA_REQUIRE_SIM is set but Meta-World does not import ({error})")
        pytest.skip(f"Meta-World is not installed ({error})")
    return True
