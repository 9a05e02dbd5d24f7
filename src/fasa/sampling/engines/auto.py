"""``auto``: per batch size, whichever engine is fastest on this machine, measured on the first calls."""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import torch

from fasa.sampling.engines.base import Engine

AUTO_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
"""Batch sizes ``auto`` measures at; a call is decided by the smallest bucket at least its size."""


class AutoEngine(Engine):
    """Per batch size, the fastest of ``candidates`` on this machine.

    The first call at a batch size of a new bucket (:data:`AUTO_BUCKETS`) times every candidate on
    that call's own inputs, in interleaved rounds (medians: the machine is shared), and the bucket
    keeps the winner; the call returns the winner's output. A server's warm-up, which calls every
    batch size, so measures before the first request.

    ``store``: a JSON file beside the exported graph (keyed by the weights, the exporter, the device and
    the thread count) that keeps each bucket's winner across processes, so that this machine measures a
    policy once and every later run of it (a resumed evaluation, each worker of a pool) samples on the same
    engine; it is measured again only when the candidates differ from those it was measured on.
    """

    name = "auto"

    def __init__(self, candidates: dict[str, Engine], rounds: int = 5, store: Path | None = None) -> None:
        if not candidates:
            raise ValueError("auto needs at least one candidate engine")
        self.candidates, self.rounds, self.store = candidates, rounds, store
        self.choices: dict[int, str] = {}
        """The engine each measured bucket runs on."""
        self.timings: dict[int, dict[str, float]] = {}
        """Each bucket's median milliseconds per candidate."""
        self._lock = threading.Lock()
        self._load()

    def _load(self) -> None:
        if self.store is None or not self.store.is_file():
            return
        try:
            saved = json.loads(self.store.read_text())
            if sorted(saved["candidates"]) != sorted(self.candidates):
                return
            for bucket, choice in saved["choices"].items():
                if choice in self.candidates:
                    self.choices[int(bucket)] = choice
                    self.timings[int(bucket)] = saved.get("timings", {}).get(bucket, {})
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            self.choices, self.timings = {}, {}  # a damaged file is measured again and rewritten

    def _save(self) -> None:
        if self.store is None:
            return
        data = {
            "candidates": sorted(self.candidates),
            "choices": {str(b): c for b, c in sorted(self.choices.items())},
            "timings": {str(b): t for b, t in sorted(self.timings.items())},
        }
        try:
            self.store.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd, tmp = tempfile.mkstemp(dir=self.store.parent, suffix=".tmp")
            with os.fdopen(fd, "w") as file:
                json.dump(data, file, indent=1)
            os.replace(tmp, self.store)
        except OSError:
            pass  # a read-only cache only costs a measurement next time

    @property
    def chosen(self) -> str | None:
        """The one engine every measured bucket runs on, or None (none measured yet, or buckets disagree)."""
        names = set(self.choices.values())
        return names.pop() if len(names) == 1 else None

    @staticmethod
    def bucket(batch: int) -> int:
        return next((b for b in AUTO_BUCKETS if b >= batch), AUTO_BUCKETS[-1])

    def choose(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> Engine:
        bucket = self.bucket(sample.shape[0])
        if bucket not in self.choices:
            with self._lock:
                if bucket not in self.choices:
                    self.timings[bucket] = self._measure(sample, timestep, condition)
                    self.choices[bucket] = min(self.timings[bucket], key=self.timings[bucket].get)
                    self._save()
        return self.candidates[self.choices[bucket]]

    def _measure(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> dict[str, float]:
        if len(self.candidates) == 1:
            return {next(iter(self.candidates)): 0.0}
        times: dict[str, list[float]] = {name: [] for name in self.candidates}
        for engine in self.candidates.values():  # warm-up: a first call at a new shape builds kernels
            engine(sample, timestep, condition)
        # a GPU returns before it has computed: wait for it, or the clock reads the launch only
        synchronize = torch.cuda.synchronize if sample.device.type == "cuda" else (lambda: None)
        for _ in range(self.rounds):
            for name, engine in self.candidates.items():
                synchronize()
                start = time.perf_counter()
                engine(sample, timestep, condition)
                synchronize()
                times[name].append((time.perf_counter() - start) * 1e3)
        return {name: statistics.median(values) for name, values in times.items()}

    def __call__(self, sample: torch.Tensor, timestep: Any, condition: torch.Tensor) -> torch.Tensor:
        return self.choose(sample, timestep, condition)(sample, timestep, condition)

    def describe(self) -> dict:
        return {**super().describe(), "candidates": list(self.candidates), "choices": dict(self.choices)}
