"""The fastest engine as the default: ``auto`` keeps what it measured beside the exported graph, and a new run
records the engine that ran by name (fasa.sampling.engines.auto, fasa.eval.default_engine)."""

from __future__ import annotations

import json
import time

import torch

from fasa.sampling.engines import AutoEngine, Engine


class Timed(Engine):
    """An engine that takes ``delay`` seconds a call and counts its calls."""

    def __init__(self, name: str, delay: float) -> None:
        self.name, self.delay, self.calls = name, delay, 0

    def __call__(self, sample, timestep, condition):
        self.calls += 1
        time.sleep(self.delay)
        return sample * 0 + (1.0 if self.name == "fast" else 2.0)


def inputs(batch: int = 1):
    return torch.zeros(batch, 4, 2), torch.zeros(batch), torch.zeros(batch, 3)


def test_auto_keeps_its_measurement_across_processes_in_its_store(tmp_path):
    store = tmp_path / "auto" / "policy.json"
    first = AutoEngine({"slow": Timed("slow", 0.004), "fast": Timed("fast", 0.0)}, rounds=3, store=store)
    assert float(first(*inputs()).mean()) == 1.0  # the winner's output
    assert first.choices == {1: "fast"} and first.chosen == "fast"
    saved = json.loads(store.read_text())
    assert saved["choices"] == {"1": "fast"} and saved["candidates"] == ["fast", "slow"]

    # a later process with the same store runs the winner at once: nothing is timed again
    slow, fast = Timed("slow", 0.004), Timed("fast", 0.0)
    again = AutoEngine({"slow": slow, "fast": fast}, rounds=3, store=store)
    again(*inputs())
    assert (slow.calls, fast.calls) == (0, 1) and again.chosen == "fast"


def test_auto_measures_again_where_the_candidates_differ_or_the_store_is_damaged(tmp_path):
    store = tmp_path / "policy.json"
    store.write_text(json.dumps({"candidates": ["fast", "slow"], "choices": {"1": "slow"}}))
    only = Timed("traced", 0.0)
    auto = AutoEngine({"traced": only}, store=store)  # OpenVINO and ONNX Runtime missing here
    assert auto.choices == {}
    auto(*inputs())
    assert auto.chosen == "traced" and json.loads(store.read_text())["candidates"] == ["traced"]
    store.write_text("{not json")
    assert AutoEngine({"traced": Timed("traced", 0.0)}, store=store).choices == {}


def test_buckets_that_disagree_have_no_single_chosen_engine(tmp_path):
    auto = AutoEngine({"a": Timed("a", 0.0), "b": Timed("b", 0.0)}, store=None)
    auto.choices = {1: "a", 2: "b"}
    assert auto.chosen is None
