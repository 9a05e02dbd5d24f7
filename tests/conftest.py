import os

import pytest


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
