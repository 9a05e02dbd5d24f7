"""The experiment files that sweep `fasa loadtest --serve` plan what the committed sweeps hold, and their summary
step recomputes the committed summaries (legacy/results/serve and legacy/results/engines/serve: both measured the
first-recipe PickCube U-Net, now legacy/checkpoints/PickCube-v1)."""

import json
import sys
from pathlib import Path

import pytest

from fasa.eval.sweep import load_experiment, plan

ROOT = Path(__file__).resolve().parents[2]


def loadtest_runs(name: str, **overrides) -> list:
    runs = plan(load_experiment(ROOT / "experiments" / name), overrides)
    assert all(r.python == sys.executable and not r.skipped for r in runs)
    return runs


def option(argv: tuple[str, ...], flag: str) -> list[str]:
    start = argv.index(flag) + 1
    end = next((i for i in range(start, len(argv)) if argv[i].startswith("--")), len(argv))
    return list(argv[start:end])


RETIRED_POLICY = {"policy": "legacy/checkpoints/PickCube-v1"}
"""The weights the committed sweeps served (checkpoints/PickCube-v1 when they ran), where they are now."""


@pytest.mark.parametrize(
    ("name", "root", "overrides"),
    [
        # how the committed sweep was measured (15 s per point after a 2 s warm-up)
        ("loadtest.toml", "legacy/results/serve", {"duration": 15, "warmup": 2}),
        ("engines-loadtest.toml", "legacy/results/engines/serve", {}),
    ],
)
def test_each_experiment_plans_exactly_the_committed_sweep(name, root, overrides):
    """Every committed configuration folder is one planned server, every clients-N.json one of its counts
    under the same options (so the sweep, run again on the weights it served, skips them all), and the last step
    is the summary."""
    overrides = overrides | RETIRED_POLICY | {"out": root}
    runs = loadtest_runs(name, **overrides)
    *serves, summary = runs
    assert summary.argv == ("loadtest", "--summarize", root, "--budget-ms", "200")
    committed = {p.parent.name for p in (ROOT / root).glob("*/clients-*.json")}
    assert {Path(option(r.argv, "--out")[0]).name for r in serves} == committed
    for run in serves:
        assert "--serve" in run.argv and option(run.argv, "--policy") == [RETIRED_POLICY["policy"]]
        assert option(run.argv, "--sampler") == ["ddim"] and option(run.argv, "--base-steps") == ["16"]
        folder = ROOT / option(run.argv, "--out")[0]
        label = option(run.argv, "--label")[0]
        assert label == folder.name
        reports = [json.loads(p.read_text()) for p in folder.glob("clients-*.json")]
        assert sorted(r["clients"] for r in reports) == sorted(int(n) for n in option(run.argv, "--clients"))
        for report in reports:
            assert report["label"] == label
            assert report["duration_s"] == float(option(run.argv, "--duration")[0])
            assert report["warmup_s"] == float(option(run.argv, "--warmup")[0])
            assert report["rate_hz_per_robot"] == float(option(run.argv, "--rate")[0])
        mode, batch, engine = (option(run.argv, flag)[0] for flag in ("--mode", "--max-batch", "--engine"))
        assert label == f"{mode}-batch{batch}" + ("" if engine == "traced" else f"-{engine}")


def test_the_summaries_the_experiments_end_in_are_the_committed_ones(tmp_path):
    """The summary step recomputes each committed summary.json from its reports (copied: results stay as they are)."""
    import shutil

    from fasa.serve.loadtest.summary import summarize_results

    for root in ("legacy/results/serve", "legacy/results/engines/serve"):
        copy = tmp_path / root
        for path in (ROOT / root).glob("*/clients-*.json"):
            (copy / path.parent.name).mkdir(parents=True, exist_ok=True)
            shutil.copy(path, copy / path.parent.name / path.name)
        summary = summarize_results(copy, 200.0)
        assert json.loads(json.dumps(summary)) == json.loads((ROOT / root / "summary.json").read_text())
