"""The committed record of the LeRobot training run (scripts/lerobot_train.sh): its loss curve and cost.

    python scripts/lerobot_train_log.py RUN_DIR LOG [LOG ...] --out results/lerobot/train

LOG: lerobot-train's stdout, in the order the parts ran (a run resumed from a checkpoint has one per part). LeRobot
prints the step rounded ("step:1K"), so each log line's step comes from its position: --log_freq (100) apart, after
the step the part resumed from (the checkpoint's training_step.json for every later part). Writes OUT/loss.csv (step,
time, loss, grad norm, lr, update and data seconds) and OUT/train.json (steps, wall time, it/s, final loss, the
checkpoint and the exact arguments), and copies LeRobot's train_config.json there and the saved policy's other files
but its weights (config.json, the processors' JSON and safetensors, fasa_stats.json) to OUT/policy_files, and each
LOG, less its progress bars, to OUT/LOG.stdout.txt.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import re
import shutil
from pathlib import Path

LINE = re.compile(
    r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) \S+ step:\S+ smpl:\S+ ep:\S+ epch:(\S+) loss:(\S+) grdn:(\S+) "
    r"lr:(\S+) updt_s:(\S+) data_s:(\S+)"
)
START = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) \S+ Start offline training")
RESUME = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) \S+ Checkpoint policy after step (\d+)")


def parse(log: Path, first_step: int, every: int) -> tuple[list[dict], dt.datetime, dt.datetime]:
    text = log.read_text(errors="replace").replace("\r", "\n")
    started = dt.datetime.fromisoformat(START.search(text).group(1))
    rows, last = [], started
    for i, match in enumerate(LINE.finditer(text)):
        when = dt.datetime.fromisoformat(match.group(1))
        epoch, loss, grad, lr, update, data = (float(x) for x in match.groups()[1:])
        rows.append(
            {"step": first_step + every * (i + 1), "time": match.group(1), "epoch": epoch, "loss": loss,
             "grad_norm": grad, "lr": lr, "update_s": update, "data_s": data}
        )  # fmt: skip
        last = when
    saves = [dt.datetime.fromisoformat(m.group(1)) for m in RESUME.finditer(text)]
    return rows, started, max([last, *saves])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("logs", type=Path, nargs="+")
    parser.add_argument("--resumed-at", type=int, nargs="*", default=[], help="the step each later part began at")
    parser.add_argument("--out", type=Path, default=Path("results/lerobot/train"))
    args = parser.parse_args()
    last = args.run / "checkpoints" / "last" / "pretrained_model"
    train_config = json.loads((last / "train_config.json").read_text())
    every = int(train_config["log_freq"])
    starts = [0, *args.resumed_at]
    rows, parts = [], []
    for log, first in zip(args.logs, starts, strict=True):
        part_rows, began, ended = parse(log, first, every)
        rows += [r for r in part_rows if r["step"] > (rows[-1]["step"] if rows else 0)]
        logged = part_rows[-1]["step"] if part_rows else first
        wall_s = (ended - began).total_seconds()
        parts.append({"log": log.name, "from_step": first, "logged_to_step": logged, "start": str(began),
                      "end": str(ended), "wall_s": wall_s})  # fmt: skip
    step = json.loads((args.run / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())["step"]
    # time training: each part from "Start offline training" to its last log line or checkpoint
    wall = sum(p["wall_s"] for p in parts)
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "loss.csv").open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    weights = last / "model.safetensors"
    record = {
        "entry_point": "lerobot-train (lerobot 0.4.4, lerobot.scripts.lerobot_train)",
        "commands": "scripts/lerobot_train.sh",
        "checkpoint_step": step,
        "steps_requested": train_config["steps"],
        "batch_size": train_config["batch_size"],
        "samples_seen": step * train_config["batch_size"],
        "final_logged": rows[-1],
        "loss_first_logged": rows[0],
        "loss_min": min(r["loss"] for r in rows),
        "wall_time_s": round(wall, 1),
        "steps_per_s": round((rows[-1]["step"]) / wall, 3) if wall else None,
        "parts": parts,
        "num_workers": train_config["num_workers"],
        "device": train_config["policy"]["device"],
        "weights_bytes": weights.stat().st_size,
        "machine": "2-core x86-64 CPU shared with another training job; one core, OMP_NUM_THREADS=1, no GPU",
    }
    (args.out / "train.json").write_text(json.dumps(record, indent=2) + "\n")
    shutil.copy(last / "train_config.json", args.out / "train_config.json")
    for log in args.logs:  # the stdout itself, less tqdm's progress bars and the datasets library's Map bars
        lines = log.read_text(errors="replace").replace("\r", "\n").splitlines()
        kept = [re.sub(r"^Training: [^]]*\] ?", "", line) for line in lines]
        kept = [line for line in kept if line.strip() and not line.startswith(("Training: ", "Map:"))]
        (args.out / f"{log.stem}.stdout.txt").write_text("\n".join(kept) + "\n")
    files = args.out / "policy_files"  # LeRobot's saved policy but its weights (config, processors, fasa_stats.json)
    files.mkdir(exist_ok=True)
    for path in sorted(last.iterdir()):
        if path.is_file() and path.name not in ("model.safetensors", "train_config.json"):
            shutil.copy(path, files / path.name)
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
