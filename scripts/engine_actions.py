"""Every shipped checkpoint's actions under each engine beside the eager module's: the largest difference.

    .venv/bin/python scripts/engine_actions.py            # writes results/engines/actions.json

The same observation, samplers, step counts and seed as the golden actions of tests/unit/test_shipped.py, on
one thread; the ONNX graphs come from (or go into) the user's cache, as `--engine onnxruntime` uses it.
tests/unit/test_engines.py asserts the 1e-5 bound this file records.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "unit"))

from test_shipped import CHECKPOINTS, SAMPLERS, SHIPPED, golden_observation  # noqa: E402

from fasa.io import weights_digest, write_json_atomic  # noqa: E402
from fasa.policies.diffusion_policy import DiffusionPolicy  # noqa: E402
from fasa.provenance import cpu_model, machine  # noqa: E402
from fasa.sampling.engines import exporter_versions  # noqa: E402

ENGINES = ("traced", "onnxruntime", "openvino")
OUT = ROOT / "results" / "engines" / "actions.json"


def actions(policy: DiffusionPolicy) -> dict[str, np.ndarray]:
    encoding = policy.encode(golden_observation(policy))
    own = (policy.config.sampler, policy.config.num_inference_steps)
    samplers = [(n, k) for n, k in SAMPLERS if n in policy.objective.samplers]
    result = {}
    for name, steps in samplers + ([own] if own not in samplers else []):
        policy.use_sampler(name, steps)
        result[f"{name}{steps}"] = policy.generate(encoding, steps, torch.Generator().manual_seed(0))
    return result


def main() -> None:
    torch.set_num_threads(1)
    rows = {}
    for task in SHIPPED:
        reference = actions(DiffusionPolicy.load(CHECKPOINTS / task))
        rows[task] = {}
        for engine in ENGINES:
            policy = DiffusionPolicy.load(CHECKPOINTS / task, engine=engine)
            if policy.engine != engine:
                rows[task][engine] = {"fallback": policy._engine.fallback}
                continue
            got = actions(policy)
            per = {key: float(np.abs(got[key] - reference[key]).max()) for key in reference}
            rows[task][engine] = {"max_abs_difference": max(per.values()), "per_sampler": per}
        print(task, {e: f"{v.get('max_abs_difference', float('nan')):.1e}" for e, v in rows[task].items()}, flush=True)
    worst = {
        engine: max(rows[task][engine].get("max_abs_difference", float("inf")) for task in rows) for engine in ENGINES
    }
    result = {
        "command": "python scripts/engine_actions.py",
        "machine": f"{machine()}, {cpu_model()}",
        "reference": "eager (the torch module), same observation, step counts and seed as tests/unit/test_shipped.py",
        "versions": exporter_versions(),
        "worst": worst,
        "checkpoints": rows,
        "weights": {task: weights_digest(CHECKPOINTS / task) for task in rows},  # which weights each row measured
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(OUT, result)
    print(f"worst: {worst} -> {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
