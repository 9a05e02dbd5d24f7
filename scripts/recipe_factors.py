"""Controlled training experiments: which of LeRobot's choices make its Diffusion Policy stronger (#23).

On the same PickCube demonstrations, LeRobot's own ``lerobot-train`` reached a much higher
success than this project's recipe. Each run below trains the project's U-Net with one factor
changed, from either end: the project's recipe with one of LeRobot's choices switched on
(``P+...``), and LeRobot's recipe (all its choices, in this project's trainer) with one of the
project's switched back (``L-...``). Every run then gets

* a closed-loop evaluation: ``fasa eval`` baseline at DDIM K = 16 on the same seeds (paired);
* an open-loop action error on held-out demonstrations (motion-planned from seeds the training
  set does not use), in raw action units, with the sampler's noise fixed per window;
* its training time and final loss, from the run's own files.

Resumable at every stage: a finished training, evaluation or record is reused; a killed run
resumes its training state. Results go to ``results/recipe/NAME/`` (record.json, the eval
folder) and the table to the docs page ``docs/recipe.md`` (generated: edit this script, not the page).

    .venv/bin/python scripts/recipe_factors.py               # every run, two at a time
    .venv/bin/python scripts/recipe_factors.py --only P L    # some runs
    .venv/bin/python scripts/recipe_factors.py --table       # the table from what is finished
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

TASK = "PickCube-v1"
ITERATIONS = 2500
EPISODES = 50
FULL_EPISODES = 100
"""A full-budget run (NAME@ITERATIONS, e.g. L@8000: LeRobot's choices at LeRobot's own 8000 steps) is evaluated
on 100 episodes, as the shipped policies' baselines are."""
SEED = 1000
SAMPLER, STEPS = "ddim", 16
HELDOUT = Path("data/heldout")
RUNS = Path("runs/recipe")
RESULTS = Path("results/recipe")
PAGE = Path("docs/recipe.md")
WINDOWS = 60

from fasa.policies.diffusion_policy.training_args import RECIPES  # noqa: E402  (torch-free)

LEROBOT = RECIPES["lerobot"]
"""LeRobot 0.4.4's Diffusion Policy choices that differ from the project's first recipe (`fasa train --recipe
lerobot`, read from results/lerobot/train/train_config.json and LeRobot's DiffusionConfig): the rest (U-Net
widths, kernel, groups, horizons, DDPM 100 squaredcos epsilon with clipping, lr 1e-4, cosine with 500 warm-up
steps, weight decay 1e-6) is the same in both."""
PROJECT = RECIPES["first"]
"""The project's first recipe (`fasa train --recipe first`), which trained the first shipped checkpoints."""
FACTOR_GROUPS = {
    "act": ("action_norm",),
    "obs": ("obs_norm",),
    "batch": ("batch_size",),
    "optim": ("grad_clip", "adam_betas"),
    "ema": ("ema",),
    "embed": ("step_embed_dim",),
}
"""One factor each (the optimizer's gradient clipping and betas go together: both are LeRobot's
optimizer preset)."""
ORDER = (
    "P",
    "L",
    "P+act",
    "L-act",
    "P+obs",
    "L-obs",
    "P+batch",
    "L-ema",
    "P+optim",
    "P+embed",
    "L-batch",
    "P+ema",
    "L-optim",
    "L-embed",
)
"""The most informative runs first, so a session that ends early has the main comparisons."""


def budget_of(name: str) -> tuple[int, int]:
    """(iterations, evaluation episodes) of a run name: the screening budget, or NAME@ITERATIONS's."""
    _, at, iterations = name.partition("@")
    if not at:
        return ITERATIONS, EPISODES
    if not iterations.isdigit() or int(iterations) < 1:
        raise SystemExit(f"unknown run {name!r}: NAME@ITERATIONS takes a positive step count")
    return int(iterations), FULL_EPISODES


def settings_of(name: str) -> dict:
    """The recipe of a run name: P or L, optionally +GROUP (from P) or -GROUP (from L), optionally @ITERATIONS."""
    budget_of(name)
    name = name.partition("@")[0]
    base, sign, group = name[0], name[1:2], name[2:]
    recipe = dict(PROJECT if base == "P" else LEROBOT)
    if sign:
        if (base, sign) not in (("P", "+"), ("L", "-")) or group not in FACTOR_GROUPS:
            raise SystemExit(f"unknown run {name!r}: P, L, P+GROUP or L-GROUP with GROUP in {sorted(FACTOR_GROUPS)}")
        source = LEROBOT if base == "P" else PROJECT
        for key in FACTOR_GROUPS[group]:
            recipe[key] = source[key]
    return recipe


def train_command(name: str) -> list[str]:
    recipe = settings_of(name)
    command = [
        str(Path(sys.executable).parent / "fasa"),
        "train",
        "--task",
        TASK,
        "--iterations",
        str(budget_of(name)[0]),
        "--threads",
        "1",
        "--out",
        str(RUNS / name),
        "--action-norm",
        recipe["action_norm"],
        "--obs-norm",
        recipe["obs_norm"],
        "--batch-size",
        str(recipe["batch_size"]),
        "--grad-clip",
        str(recipe["grad_clip"]),
        "--adam-betas",
        *(str(b) for b in recipe["adam_betas"]),
        "--step-embed-dim",
        str(recipe["step_embed_dim"]),
    ]
    command.append("--ema" if recipe["ema"] else "--no-ema")
    return command


def eval_command(name: str) -> list[str]:
    return [
        str(Path(sys.executable).parent / "fasa"),
        "eval",
        "--task",
        TASK,
        "--policy",
        str(RUNS / name / "policy"),
        "--sampler",
        SAMPLER,
        "--base-steps",
        str(STEPS),
        "--modes",
        "baseline",
        "--episodes",
        str(budget_of(name)[1]),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--threads",
        "1",
        "--out",
        str(RESULTS / name / "eval"),
    ]


def run_logged(command: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as handle:
        handle.write(f"$ {' '.join(command)}\n")
        handle.flush()
        environment = os.environ | {"TQDM_MININTERVAL": "30"}
        done = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=environment)
    if done.returncode:
        raise RuntimeError(f"{command[1]} failed with exit {done.returncode}; see {log}")


def heldout_error(policy_dir: Path) -> dict:
    """Mean absolute action error (raw units) of DDIM-16 chunks on held-out demonstration windows."""
    import numpy as np
    import torch

    from fasa.data.demos import demo_dir, load_demos
    from fasa.policies.diffusion_policy import DiffusionPolicy

    torch.set_num_threads(1)
    states, actions, _ = load_demos(demo_dir(HELDOUT, TASK))
    rng = np.random.default_rng(0)
    policy = DiffusionPolicy.load(policy_dir)
    policy.use_sampler(SAMPLER, STEPS)
    horizon = policy.config.act_horizon
    errors = []
    for index in range(WINDOWS):
        episode = int(rng.integers(len(actions)))
        t = int(rng.integers(1, len(actions[episode]) - horizon))
        observed = policy.encode(states[episode][t - 1 : t + 1])
        chunk = policy.generate(observed, STEPS, torch.Generator().manual_seed(index))
        errors.append(float(np.abs(chunk - actions[episode][t : t + horizon]).mean()))
    return {
        "mean_abs_error": float(np.mean(errors)),
        "sem": float(np.std(errors, ddof=1) / math.sqrt(len(errors))),
        "windows": len(errors),
        "heldout_demos": len(actions),
    }


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    centre = (successes + z * z / 2) / (n + z * z)
    half = z * math.sqrt(successes * (n - successes) / n + z * z / 4) / (n + z * z)
    return centre - half, centre + half


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def run(name: str) -> dict:
    out = RESULTS / name
    record_path = out / "record.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    log = RUNS / name / "experiment.log"
    started = time.time()
    if not (RUNS / name / "policy" / "config.json").exists():
        print(f"[{name}] training", flush=True)
        run_logged(train_command(name), log)
    summary = out / "eval" / "summary.json"
    if not summary.exists():
        print(f"[{name}] evaluating", flush=True)
        run_logged(eval_command(name), log)
    print(f"[{name}] open-loop error", flush=True)
    openloop = heldout_error(RUNS / name / "policy")
    config = json.loads((RUNS / name / "policy" / "config.json").read_text())
    losses = [json.loads(line)["loss"] for line in (RUNS / name / "train_log.jsonl").read_text().splitlines()]
    episodes = [json.loads(line) for line in (out / "eval" / "episodes.jsonl").read_text().splitlines() if line]
    outcomes = [e["success"] for e in episodes if e["mode"] == "baseline"]  # success_once, as the summary counts it
    successes = sum(bool(o) for o in outcomes)
    low, high = wilson(successes, len(outcomes))
    record = {
        "name": name,
        "recipe": settings_of(name),
        "train_command": " ".join(train_command(name)[1:]),
        "eval_command": " ".join(eval_command(name)[1:]),
        "iterations": budget_of(name)[0],
        "train_minutes": round(config["training"]["train_seconds"] / 60, 1),
        "final_loss_mean_last_10_logs": round(sum(losses[-10:]) / len(losses[-10:]), 5),
        "success": successes / len(outcomes),
        "success_ci95": [round(low, 3), round(high, 3)],
        "episodes": len(outcomes),
        "seeds": [SEED, SEED + len(outcomes) - 1],
        "sampler": f"{SAMPLER}-{STEPS}",
        "heldout_openloop": openloop,
        "wall_minutes_this_session": round((time.time() - started) / 60, 1),
    }
    write_json(record_path, record)
    print(f"[{name}] success {record['success']:.0%}", flush=True)
    return record


def table() -> str:
    records = [json.loads(p.read_text()) for p in sorted(RESULTS.glob("*/record.json"))]
    order = {name: index for index, name in enumerate(ORDER)}
    records.sort(key=lambda r: (order.get(r["name"].partition("@")[0], len(ORDER)), r["iterations"]))
    lines = [
        "# Training recipe factors",
        "",
        f"{TASK}: screening runs at {ITERATIONS} iterations and {EPISODES} paired episodes, full-budget runs "
        f"(NAME@ITERATIONS) at {FULL_EPISODES}, all at {SAMPLER.upper()} K = {STEPS} with seeds from {SEED}.",
        "Generated by `.venv/bin/python scripts/recipe_factors.py --table` from `results/recipe/*/record.json`",
        "(each record names its training and evaluation commands).",
        "P: the project's first recipe; L: LeRobot 0.4.4's Diffusion Policy choices in this project's trainer;",
        "P+GROUP switches one of LeRobot's choices on, L-GROUP switches one back to the project's.",
        "Open-loop error: mean |a - a_demo| over 60 held-out windows (raw action units, ± standard error).",
        "",
        "| run | iterations | action norm | obs norm | batch | grad clip, betas | EMA | step embed "
        "| success [95 % CI] (episodes) | open-loop error | final loss | train min |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        s, o = r["recipe"], r["heldout_openloop"]
        low, high = r["success_ci95"]
        lines.append(
            f"| {r['name']} | {r['iterations']} | {s['action_norm']} | {s['obs_norm']} | {s['batch_size']} | "
            f"{s['grad_clip']:g}, {s['adam_betas'][0]:g} | {'yes' if s['ema'] else 'no'} | {s['step_embed_dim']} | "
            f"{r['success']:.0%} [{low:.0%}, {high:.0%}] ({r['episodes']}) | "
            f"{o['mean_abs_error']:.4f} ± {o['sem']:.4f} | "
            f"{r['final_loss_mean_last_10_logs']:.4f} | {r['train_minutes']} |"
        )
    full = [r for r in records if "@" in r["name"]]
    if full:
        lines += [
            "",
            "Full-budget runs against the first-recipe U-Net and LeRobot's own Diffusion Policy on the same env seeds "
            "(paired by seed; each policy draws its own sampler noise): success difference in points, 95 % interval.",
            "",
            "| run | " + " | ".join(REFERENCES) + " |",
            "|---|" + "---|" * len(REFERENCES),
        ]
        for r in full:
            cells = [
                paired_difference(RESULTS / r["name"] / "eval" / "episodes.jsonl", Path(path))
                for path in REFERENCES.values()
            ]
            lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    lines += retrain_table()
    lines += class_retrain_table()
    return "\n".join(lines) + "\n"


RETRAINS = {"retrain": 100, "retrain-300": 300, "retrain-500": 500, "retrain-long": 300}
"""Each retraining's folder under results/recipe (and checkpoints/ while staged) and its demonstrations per task:
experiments/retrain.toml, then on more (experiments/retrain-demos.toml: StackCube's 300, then for the U-Nets that
missed their target PickCube's 300 and StackCube's 500), then StackCube's 300 for longer
(experiments/retrain-unet-long.toml)."""
EXTENDS = {"retrain-300": "retrain", "retrain-500": "retrain", "retrain-long": "retrain-300"}
"""The retraining each one changes one thing of, which it is paired with by seed at DDPM K = 100: more
demonstrations than the 100-demonstration one, or more iterations on the same 300."""
RETRAIN_TARGETS = {"PickCube-v1": 0.90, "PushCube-v1": 0.90, "StackCube-v1": 0.80}
"""#23's targets at each policy's own sampler (the U-Net's DDPM K = 100), seeds 1000-1099."""


def _success(summary: Path) -> str:
    base = json.loads(summary.read_text())["modes"]["baseline"]
    low, high = base["success_ci95"]
    return f"{base['success_rate']:.0%} [{low:.0%}, {high:.0%}] ({base['episodes']})"


def first_recipe(relative: str) -> Path:
    """A first-recipe U-Net's result: under legacy/ where its checkpoint was retired, else where it still is."""
    retired = Path("legacy") / relative
    return retired if retired.exists() else Path(relative)


def quotes(manifest: Path, summary: Path) -> bool:
    """Whether the checkpoint's manifest quotes this very baseline summary: the weights that summary measured are
    the ones in that folder (a staged or replaced checkpoint's manifest quotes another)."""
    return manifest.exists() and json.loads(manifest.read_text()).get("baseline", {}).get("results") == str(summary)


def retrain_manifest(variant: str, task: str) -> Path:
    """The retrained checkpoint's manifest: staged in checkpoints/VARIANT/TASK, or promoted to checkpoints/TASK."""
    staged = Path("checkpoints") / variant / task / "manifest.json"
    return staged if staged.exists() else Path("checkpoints") / task / "manifest.json"


def retrainings():
    """Each U-Net retraining measured so far: (variant, demonstrations, task, target, its DDPM-100 and DDIM-16
    summaries, its manifest, whether that manifest is this retraining's (it quotes this very summary: a
    checkpoints/TASK that holds other weights is not), and whether it ships in checkpoints/TASK)."""
    for variant, demos in RETRAINS.items():
        for task, target in RETRAIN_TARGETS.items():
            folder = RESULTS / variant
            own, ddim = folder / f"{task}-ddpm-100" / "summary.json", folder / f"{task}-ddim-16" / "summary.json"
            if not own.exists():
                continue
            manifest = retrain_manifest(variant, task)
            own_manifest = quotes(manifest, own)
            promoted = own_manifest and manifest.parent.parent.name == "checkpoints"
            yield variant, demos, task, target, own, ddim, manifest, own_manifest, promoted


def retrain_table() -> list[str]:
    """The U-Nets retrained with `fasa train`'s default recipe (`fasa sweep experiments/retrain.toml`), each beside
    its target and the first-recipe checkpoint of the same task."""
    rows = []
    for variant, demos, task, target, own, ddim, manifest, own_manifest, promoted in retrainings():
        base = json.loads(own.read_text())["modes"]["baseline"]
        met = "met" if base["success_rate"] >= target else f"missed by {100 * (target - base['success_rate']):.0f}"
        first = first_recipe(f"results/baseline/{task}-ddpm-100/summary.json")
        knee = first_recipe(f"results/knee/{task}-ddim-16/episodes.jsonl")
        versus = paired_difference(ddim.parent / "episodes.jsonl", knee) if ddim.exists() and knee.exists() else "-"
        # one thing changed (more demonstrations, or more iterations): paired by seed at DDPM K = 100
        before = RESULTS / EXTENDS.get(variant, variant) / f"{task}-ddpm-100" / "episodes.jsonl"
        more = (
            "-"
            if variant not in EXTENDS or not before.exists()
            else f"{paired_difference(own.parent / 'episodes.jsonl', before)} ({EXTENDS[variant]})"
        )
        quoted = json.loads(manifest.read_text()) if manifest.exists() else {}
        # the minutes of this retraining's checkpoint, not of whatever checkpoints/TASK holds
        minutes = quoted.get("train_wall_time_min", "-") if own_manifest else "-"
        where = "checkpoints/" + task if promoted else "staged" if manifest.parent.parent.name == variant else "no"
        rows.append(
            f"| {task} | {demos} | {_iterations(manifest) if own_manifest else '-'} | {_success(own)} | "
            f"{target:.0%}: {met} | "
            f"{_success(first) if first.exists() else '-'} | "
            f"{_success(ddim) if ddim.exists() else '-'} | {versus} | {more} | {minutes} | {where if quoted else '-'} |"
        )
    if not rows:
        return []
    return [
        "",
        "## The state U-Nets retrained with the default recipe",
        "",
        "`fasa sweep experiments/retrain.toml`: `fasa train --recipe lerobot` (the default) on the same 100 "
        "demonstrations per task, staged by `fasa ship` in `checkpoints/retrain/TASK` and measured on seeds from "
        f"{SEED}; a staged one that beats the first-recipe checkpoint is promoted to `checkpoints/TASK`, and the "
        "first-recipe one with every result that measured it moves to `legacy/` (legacy/README.md). The first-recipe "
        "baselines at DDPM K = 100 were measured with rollout 1 (one env reused across resets), so they are not "
        "paired with the new ones; at DDIM K = 16 the difference is paired by seed with the first-recipe U-Net's "
        "knee baseline (rollout 2), in points with a 95 % interval. The U-Nets that missed their target were "
        "retrained on more demonstrations with the same recipe and iterations (`fasa sweep "
        "experiments/retrain-demos.toml --set task=TASK demos=N`, staged in `checkpoints/retrain-N`), and "
        "StackCube's, which missed it on 300 and on 500, for 25,000 iterations on the 300 (`fasa sweep "
        "experiments/retrain-unet-long.toml`, staged in `checkpoints/retrain-long`). The last paired column holds "
        "each against the retraining it changes one thing of (named in brackets).",
        "",
        "| task | demonstrations | iterations | retrained, DDPM 100 | target | first recipe, DDPM 100 (rollout 1) "
        "| retrained, DDIM 16 | retrained - first recipe, DDIM 16 (paired) "
        "| retrained - the retraining it extends, DDPM 100 (paired) "
        "| train wall min (manifest; the CPU was shared) | shipped as |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]


CLASS_RETRAINS = {
    ("PickCube-v1", "dit"): "dpm-5",
    ("PushCube-v1", "dit"): "dpm-5",
    ("StackCube-v1", "dit"): "dpm-5",
    ("PickCube-v1", "flow"): "euler-10",
    ("PushCube-v1", "flow"): "euler-10",
}
"""The DiT and flow policies #23 retrains (experiments/retrain-classes.toml), each at its class's own sampler and K."""


CLASS_VARIANTS = ("retrain", "retrain-long")
"""Each DiT/flow retraining's results/recipe/VARIANT and checkpoints/VARIANT: retrain-classes.toml's 10,000
iterations, and experiments/retrain-dit-long.toml's longer run where the 10,000 missed the target."""


def class_retrains():
    """Each measured DiT or flow retrain: (task, class, sampler-K, its baseline summary, its manifest, whether it
    ships in checkpoints/TASK-CLASS, known by that manifest quoting this very summary)."""
    for (task, policy_class), setting in CLASS_RETRAINS.items():
        name = f"{task}-{policy_class}"
        for variant in CLASS_VARIANTS:
            own = RESULTS / variant / f"{name}-{setting}" / "summary.json"
            if not own.exists():
                continue
            shipped = Path("checkpoints") / name / "manifest.json"
            promoted = quotes(shipped, own)
            manifest = shipped if promoted else Path("checkpoints") / variant / name / "manifest.json"
            yield task, policy_class, setting, own, manifest, promoted


def _iterations(manifest: Path) -> str:
    return f"{json.loads(manifest.read_text())['iterations']:,}" if manifest.exists() else "-"


def class_retrain_table() -> list[str]:
    """The DiT and flow policies retrained with the default recipe (staged in checkpoints/retrain/TASK-CLASS, or
    promoted to checkpoints/TASK-CLASS), each beside its target and the first-recipe policy of the same task and
    class on the same seeds (paired)."""
    rows = []
    for task, policy_class, setting, own, manifest, promoted in class_retrains():
        name = f"{task}-{policy_class}"
        base = json.loads(own.read_text())["modes"]["baseline"]
        target = RETRAIN_TARGETS[task]
        met = "met" if base["success_rate"] >= target else f"missed by {100 * (target - base['success_rate']):.0f}"
        # the first-recipe policy's baseline: under legacy/ once the retrained one replaced it
        first = Path("legacy/results/baseline") / f"{name}-{setting}"
        first = first if first.exists() else Path("results/baseline") / f"{name}-{setting}"
        versus = (
            paired_difference(own.parent / "episodes.jsonl", first / "episodes.jsonl")
            if (first / "episodes.jsonl").exists()
            else "-"
        )
        minutes = json.loads(manifest.read_text()).get("train_wall_time_min", "-") if manifest.exists() else "-"
        rows.append(
            f"| {task} | {policy_class} | {_iterations(manifest)} | {setting} | {_success(own)} | "
            f"{target:.0%}: {met} | "
            f"{_success(first / 'summary.json') if first.exists() else '-'} | {versus} | {minutes} | "
            f"{f'`checkpoints/{name}`' if promoted else 'staged'} |"
        )
    if not rows:
        return []
    return [
        "",
        "## The DiT and flow policies retrained with the default recipe",
        "",
        "`fasa sweep experiments/retrain-classes.toml`: `fasa train --policy-class dit|flow` (the default recipe) on "
        "the demonstrations of the first-recipe policies (100 per task; StackCube's DiT on the 300 its U-Net needed, "
        "so its pairing mixes the recipe with the data), staged by `fasa ship` in `checkpoints/retrain/TASK-CLASS` and "
        "measured "
        f"at the class's own sampler and K on seeds from {SEED}, paired by seed with the first-recipe policy's "
        "baseline on the same seeds (points, 95 % interval). A retrained one that beats it is promoted to "
        "`checkpoints/TASK-CLASS`, and the first-recipe one with every result that measured it moves to `legacy/`. "
        "StackCube's DiT missed its target at 10,000 iterations with its loss still falling: "
        "`fasa sweep experiments/retrain-dit-long.toml` trains it for 25,000 (staged in `checkpoints/retrain-long` "
        "until promoted).",
        "",
        "| task | class | iterations | sampler-K | retrained | target | first recipe "
        "| retrained - first recipe (paired) | train wall min (manifest; the CPU was shared) | shipped as |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]


PAPER_DP = {"PickCube-v1": "52.5 %", "PushCube-v1": "69.2 %", "StackCube-v1": "89.2 %"}
"""The paper's Diffusion Policy row on ManiSkill3 (Table 2), as #23 quotes it."""
CLASS_NAMES = {"dit": "RDT-style DiT", "flow": "flow matching (DiT)"}

README_BEGIN = "<!-- scripts/recipe_factors.py retrain: begin -->"
README_END = "<!-- scripts/recipe_factors.py retrain: end -->"


def retrain_brief() -> list[str]:
    """The README's lines on the retrained U-Nets: each one's baselines against its target, and where it ships."""
    rows = []
    for _variant, demos, task, target, own, ddim, manifest, own_manifest, promoted in retrainings():
        rows.append(
            f"| {task} | {demos} | {_iterations(manifest) if own_manifest else '-'} | {_success(own)} | "
            f"{target:.0%} | "
            f"{_success(ddim) if ddim.exists() else '-'} | "
            f"{PAPER_DP[task]} | {f'`checkpoints/{task}`' if promoted else 'staged, not shipped'} |"
        )
    classes = []
    for task, policy_class, setting, own, manifest, promoted in class_retrains():
        name = f"{task}-{policy_class}"
        classes.append(
            f"| {task} | {CLASS_NAMES[policy_class]} | {_iterations(manifest)} | {setting} | {_success(own)} | "
            f"{RETRAIN_TARGETS[task]:.0%} | "
            f"{f'`checkpoints/{name}`' if promoted else 'staged, not shipped'} |"
        )
    return [
        "| task | demonstrations | iterations | retrained U-Net, DDPM 100 | target | DDIM 16 | paper's DP (Table 2) "
        "| shipped as |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        *(
            [
                "",
                "| task | class | iterations | sampler-K | retrained | target | shipped as |",
                "|---|---|---|---|---|---|---|",
                *classes,
            ]
            if classes
            else []
        ),
        "",
        f"Success [95 % CI] (episodes) on seeds from {SEED}, from `results/recipe/retrain*/*/summary.json` "
        "(`python scripts/recipe_factors.py --table --readme README.md`); the factors and the first recipe beside "
        "them: [recipe factors](docs/recipe.md). The paper's rows are its own simulator runs, beside ours for scale, "
        "not paired.",
    ]


def write_readme_block(readme: Path) -> None:
    """Replace the text between README_BEGIN and README_END in ``readme`` with :func:`retrain_brief`."""
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise SystemExit(f"{readme} has no retrain markers ({README_BEGIN} ... {README_END})")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    readme.write_text(head + README_BEGIN + "\n" + "\n".join(retrain_brief()) + "\n" + README_END + tail)


REFERENCES = {
    "first-recipe U-Net, now legacy/ (DDIM 16)": "legacy/results/knee/PickCube-v1-ddim-16/episodes.jsonl",
    "LeRobot's lerobot-train DP (DDIM 16)": "results/lerobot/eval/PickCube-v1-lerobot-dp-ddim-16/episodes.jsonl",
}
"""The committed baselines of the same task, sampler and seeds that a full-budget run is held against."""


def paired_difference(ours: Path, theirs: Path) -> str:
    """Our baseline's success minus theirs on their common env seeds, with a normal 95 % interval."""

    def outcomes(path: Path) -> dict[int, bool]:
        lines = [json.loads(line) for line in path.read_text().splitlines() if line]
        return {e["seed"]: bool(e["success"]) for e in lines if e["mode"] == "baseline"}

    a, b = outcomes(ours), outcomes(theirs)
    seeds = sorted(set(a) & set(b))
    diffs = [a[s] - b[s] for s in seeds]
    n = len(diffs)
    mean = sum(diffs) / n
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1)) if n > 1 else 0.0
    half = 1.96 * sd / math.sqrt(n)
    return (
        f"{100 * mean:+.0f} [{100 * (mean - half):+.1f}, {100 * (mean + half):+.1f}] "
        f"({100 * sum(b[s] for s in seeds) / n:.0f} % there, {n} seeds)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", help="run these names only (default: all, in order)")
    parser.add_argument("--parallel", type=int, default=2, help="runs at once (one core each)")
    parser.add_argument("--table", action="store_true", help="only write the table of the finished runs")
    parser.add_argument("--readme", type=Path, help="also write the retrained U-Nets' lines into this README's block")
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    if not args.table:
        names = args.only or list(ORDER)
        for name in names:
            settings_of(name)  # unknown names fail before anything runs
        with ThreadPoolExecutor(args.parallel) as pool:
            for future in [pool.submit(run, name) for name in names]:
                try:
                    future.result()
                except RuntimeError as error:
                    print(f"error: {error}", flush=True)
                PAGE.write_text(table())
    PAGE.write_text(table())
    if args.readme is not None:
        write_readme_block(args.readme)
    print(table())


if __name__ == "__main__":
    main()
