"""Task names and their simulator families (no simulator loads)."""

import pytest

from fasa.envs.registry import MT10, canonical_task, check_task, expand_tasks, horizon, suite_of, task_family
from fasa.errors import UsageError


def test_each_task_has_one_family():
    assert task_family("PickCube-v1") == "maniskill"
    assert task_family("pick-place-v3") == task_family("metaworld/pick-place-v3") == "metaworld"
    assert canonical_task("metaworld/pick-place-v3") == "pick-place-v3" == check_task("metaworld/pick-place-v3")
    assert horizon("PickCube-v1") == 100 and horizon("reach-v3") == 500
    assert suite_of("door-open-v3") == "MT10" and suite_of("PickCube-v1") is None


def test_a_suite_stands_for_its_tasks():
    assert len(MT10) == 10 and expand_tasks(["MT10"]) == list(MT10)
    assert expand_tasks(["PickCube-v1", "metaworld/reach-v3", "reach-v3"]) == ["PickCube-v1", "reach-v3"]


def test_an_unknown_task_is_a_usage_error():
    with pytest.raises(UsageError, match="unknown task 'pick-place-v2'"):
        check_task("pick-place-v2")
    with pytest.raises(UsageError, match="unknown task"):
        expand_tasks(["MT50"])


def test_the_registry_loads_no_simulator():
    import subprocess
    import sys

    code = "import sys, fasa.envs.registry; print(any(m in sys.modules for m in ('mani_skill', 'metaworld', 'torch')))"
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
        == "False"
    )
