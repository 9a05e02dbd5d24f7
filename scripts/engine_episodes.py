"""Paired episodes under two engines: do they succeed, and step, the same?

    .venv/bin/fasa eval --task PickCube-v1 --sampler ddim --base-steps 16 --modes baseline fasa --episodes 20 \\
        --workers 1 --engine traced --out results/engines/pickcube/traced
    (the same with --engine onnxruntime --out results/engines/pickcube/onnxruntime)
    .venv/bin/python scripts/engine_episodes.py results/engines/pickcube/traced results/engines/pickcube/onnxruntime

The committed pair, legacy/results/engines/pickcube, ran on the first-recipe U-Net (legacy/checkpoints/PickCube-v1).

Writes comparison.json beside the two run folders: per mode the success of each, how many paired episodes agree
in success, env steps and every request's step count, and for the others the first request whose recorded
signals (steps, motion index, rounded as the run files store them) differ: where the trajectories part.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from fasa.io import write_json_atomic

SIGNALS = ("steps", "motion_index", "delta_vision", "delta_force")


def episodes(folder: Path) -> dict[tuple[str, int], dict]:
    lines = [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return {(line["mode"], line["episode"]): line for line in lines}


def first_difference(a: dict, b: dict) -> int | None:
    """The first request index at which any recorded signal differs (None: none does)."""
    for i in range(max(len(a["steps"]), len(b["steps"]))):
        for key in SIGNALS:
            left, right = a[key][i : i + 1], b[key][i : i + 1]
            if left != right:
                return i
    return None


def compare(first: Path, second: Path) -> dict:
    a, b = episodes(first), episodes(second)
    if set(a) != set(b):
        raise SystemExit(f"the two runs hold different episodes: {sorted(set(a) ^ set(b))[:4]} ...")
    modes = sorted({mode for mode, _ in a})
    result = {"runs": [str(first), str(second)], "engines": [], "modes": {}}
    result["engines"] = [next(iter(a.values())).get("engine"), next(iter(b.values())).get("engine")]
    for mode in modes:
        keys = sorted(k for k in a if k[0] == mode)
        same = [k for k in keys if all(a[k][f] == b[k][f] for f in ("success", "env_steps", "steps"))]
        parted = {}
        for k in keys:
            index = first_difference(a[k], b[k])
            if index is not None:
                parted[str(k[1])] = index
        result["modes"][mode] = {
            "episodes": len(keys),
            "success": [sum(a[k]["success"] for k in keys) / len(keys), sum(b[k]["success"] for k in keys) / len(keys)],
            "same_success": sum(a[k]["success"] == b[k]["success"] for k in keys),
            "same_success_env_steps_and_steps": len(same),
            "mean_steps": [
                sum(sum(a[k]["steps"]) for k in keys) / sum(len(a[k]["steps"]) for k in keys),
                sum(sum(b[k]["steps"]) for k in keys) / sum(len(b[k]["steps"]) for k in keys),
            ],
            "first_differing_request": parted,
        }
    return result


def main() -> None:
    first, second = Path(sys.argv[1]), Path(sys.argv[2])
    result = {"command": "python scripts/engine_episodes.py " + " ".join(sys.argv[1:]), **compare(first, second)}
    out = first.parent / "comparison.json"
    write_json_atomic(out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
