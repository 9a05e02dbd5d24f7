"""Training iterations per second of each policy class, interleaved on one torch thread.

Each class's model is built as `fasa train --policy-class CLASS` builds it, on the same
demonstrations, and runs the optimization loop's body (a batch of windows, the loss, backward,
AdamW, the EMA update) in rounds of ``--steps`` steps, the classes taking turns so that drift of
a shared machine hits them alike. Use it to size a training run:
iterations = seconds x it/s.

    PYTHONPATH=src python scripts/train_speed.py --demos data/demos [--task PickCube-v1] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

from fasa.policies.diffusion_policy import training
from fasa.provenance import cpu_model, machine
from fasa.train import POLICY_CLASSES, TrainArgs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=Path, default=Path("data/demos"))
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=20, help="steps per class per round")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)

    runs = {}
    for name in POLICY_CLASSES:
        train_args = TrainArgs(task=args.task, demos=args.demos, policy_class=name, batch_size=args.batch_size)
        demos = training.load_demonstrations(train_args)
        torch.manual_seed(0)
        model, targets = training.build_model(train_args, demos)
        model.train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=train_args.lr, weight_decay=train_args.weight_decay)
        ema = training.EMA(model, train_args.ema_power, train_args.ema_max)
        runs[name] = (model, training.make_batches(model, demos, targets), optimizer, ema)

    def step(name: str, index: int) -> None:
        model, batches, optimizer, ema = runs[name]
        batch = batches.sample(args.batch_size)
        loss = model.compute_loss(batch.obs, batch.actions)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        ema.update(model, index)

    for name in runs:  # warm-up
        for i in range(3):
            step(name, i)
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.rounds):
        for name in runs:
            start = time.perf_counter()
            for i in range(args.steps):
                step(name, i)
            seconds[name].append((time.perf_counter() - start) / args.steps)
    unet = statistics.median(seconds["unet"])
    result = {
        "machine": f"{machine()}, {cpu_model()}",
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "task": args.task,
        "batch_size": args.batch_size,
        "torch_threads": torch.get_num_threads(),
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "classes": {
            name: {
                "params_m": round(sum(p.numel() for p in runs[name][0].parameters()) / 1e6, 3),
                "it_per_s": round(1 / statistics.median(values), 3),
                "seconds_per_it_relative_to_unet": round(statistics.median(values) / unet, 3),
            }
            for name, values in seconds.items()
        },
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
