"""The camera policy's figures for docs/reproduction.md, from the committed files that hold them: its three
training runs (how each was trained, what it scored at DDPM-100), the state policy it builds on, the open-loop
errors of the end-to-end runs, and what the encoder costs per request. Fills the page's ``camera`` block.

    python -m fasa.reporting.camera --doc docs/reproduction.md
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from fasa.reporting.pages import write_block

BLOCK = "camera"


@dataclass(frozen=True)
class CameraRun:
    """One training run of the camera policy: its label, what set it apart, its training and its evaluation."""

    label: str
    recipe: str
    train: str
    evaluation: str


RUNS = (
    CameraRun(
        "first",
        "end to end, 256-d feature, no augmentation",
        "results/probe/PickCube-v1-rgb64-6000it-train",
        "results/probe/PickCube-v1-rgb64-6000it-ddpm-100",
    ),
    CameraRun(
        "second",
        "end to end, 64-d, `--random-shift 2`, auxiliary world-state head",
        "results/probe/PickCube-v1-rgb64-privileged-6000it-train",
        "results/probe/PickCube-v1-rgb64-privileged-6000it-ddpm-100",
    ),
    CameraRun(
        "**shipped**",
        "state completion on the state policy's denoiser, 32 keypoints",
        "results/probe/PickCube-v1-rgb64-completing-3000it-train",
        "results/baseline/PickCube-v1-rgb64-ddpm-100",
    ),
)
STATE_BASELINE = "legacy/results/baseline/PickCube-v1-ddpm-100"
"""The first-recipe state policy the shipped camera policy's denoiser comes from, on the same seeds."""
OPEN_LOOP = "legacy/results/probe/PickCube-v1-openloop.json"
FASA_RUN = "results/eval/PickCube-v1-rgb64-ddim-16"


def _read(root: Path, path: str) -> dict:
    return json.loads((root / path).read_text())


def _success(summary: dict) -> str:
    """The baseline's success with its Wilson interval and episodes: "S % (N episodes, CI LO-HI %)"."""
    row = summary["modes"]["baseline"]
    lo, hi = row["success_ci95"]
    return f"{100 * row['success_rate']:.0f} % ({row['episodes']} episodes, CI {100 * lo:.0f}-{100 * hi:.0f} %)"


def camera_block(root: Path = Path(".")) -> str:
    """The block's markdown, read from the committed files under ``root``."""
    lines = [
        "| run | recipe | training (iterations × batch) | success, DDPM-100, seeds from 1000 |",
        "|---|---|---|---|",
    ]
    for run in RUNS:
        args = _read(root, f"{run.train}/args.json")
        summary = _read(root, f"{run.evaluation}/summary.json")
        lines.append(
            f"| [{run.label}](../{run.train}) | {run.recipe} | {args['iterations']} × {args['batch_size']} | "
            f"[{_success(summary)}](../{run.evaluation}/summary.json) |"
        )
    state = _read(root, f"{STATE_BASELINE}/summary.json")
    errors = _read(root, OPEN_LOOP)["errors"]
    state_error = next(v for k, v in errors.items() if k.startswith("state"))["mean_abs_error"]
    run_errors = [v["mean_abs_error"] for k, v in errors.items() if not k.startswith("state")]
    fasa = _read(root, f"{FASA_RUN}/summary.json")["modes"]["baseline"]
    share = fasa["encode_ms"] / fasa["latency_ms"]["mean"]
    lines += [
        "",
        f"- The state policy the shipped one builds on ([`{STATE_BASELINE}`](../{STATE_BASELINE}/summary.json)): "
        f"{_success(state)} on the same seeds.",
        f"- Open-loop error on {_read(root, OPEN_LOOP)['windows']} of their own training windows "
        f"([`{OPEN_LOOP}`](../{OPEN_LOOP}), `python scripts/probe_openloop.py`): the end-to-end runs "
        f"{' and '.join(f'{e:.3f}' for e in run_errors)} against the state policy's {state_error:.3f} (mean absolute "
        "error of the sampled actions).",
        f"- The encoder's share of a DDIM-16 baseline request ([`{FASA_RUN}`](../{FASA_RUN}/summary.json), "
        f"`encode_ms` over the mean latency): {100 * share:.1f} %.",
        "",
        "_regenerate: `python -m fasa.reporting.camera --doc docs/reproduction.md`_",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--doc", type=Path, default=Path("docs/reproduction.md"), help="the page to fill")
    args = parser.parse_args(argv)
    write_block(args.doc, camera_block(), args.doc.parent, block=BLOCK)
    print(f"wrote the {BLOCK} block of {args.doc}")


if __name__ == "__main__":
    main()
