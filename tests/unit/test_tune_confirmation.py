"""The confirmation that ends `fasa tune` (fasa.tuning.confirmation): fresh blocks, the fallback order, the test."""

from __future__ import annotations

import pytest

from fasa.tuning.confirmation import Confirmation, fallback_order, record


def outcomes(block: range, baseline: list[bool], **modes: list[bool]) -> dict[tuple[str, int], bool]:
    known = {("baseline", i): won for i, won in zip(block, baseline, strict=True)}
    for mode, wins in modes.items():
        known |= {(mode.replace("_", "-"), i): won for i, won in zip(block, wins, strict=True)}
    return known


def test_the_fallback_order_is_the_answer_then_slower_kept_candidates_fewest_calls_first():
    kept = {"static-8": 8.0, "static-4": 4.0, "static-12": 12.0, "fasa-plus[min=4]": 6.5, "static-3": 3.0}
    assert fallback_order("static-4", kept) == ["static-4", "fasa-plus[min=4]", "static-8", "static-12"]
    assert fallback_order("baseline", kept) == []


def test_a_confirmed_answer_stands_on_its_own_block_after_the_search_pairs():
    conf = Confirmation(["static-4", "static-8"], first_episode=400, pairs=10, margin=0.05)
    first = conf.advance({})
    assert (first.mode, first.start, first.pairs) == ("static-4", 400, 10)
    assert first.jobs()[:4] == [("baseline", 400), ("static-4", 400), ("baseline", 401), ("static-4", 401)]
    known = outcomes(range(400, 410), [True] * 10, static_4=[True] * 10)
    assert conf.advance(known) is None and conf.answer == "static-4"
    assert conf.attempts[0]["confirmed"] and conf.attempts[0]["paired_difference"] == 0.0


def test_a_failed_answer_moves_to_the_next_kept_candidate_on_a_fresh_block():
    conf = Confirmation(["static-4", "static-8"], first_episode=400, pairs=10, margin=0.05)
    known = outcomes(range(400, 410), [True] * 10, static_4=[True] * 6 + [False] * 4)  # -40 points
    second = conf.advance(known)
    assert conf.answer is None and not conf.attempts[0]["confirmed"]
    assert (second.mode, second.start) == ("static-8", 410)  # not the failed attempt's episodes
    known |= outcomes(range(410, 420), [True] * 10, static_8=[True] * 10)
    assert conf.advance(known) is None and conf.answer == "static-8"
    rec = record(conf, seed=5000)
    assert rec["confirmed"] and rec["answer"] == "static-8"
    assert [a["seeds"] for a in rec["attempts"]] == [[5400, 5409], [5410, 5419]]


def test_when_every_kept_candidate_fails_the_answer_is_the_baseline():
    conf = Confirmation(["static-4"], first_episode=100, pairs=4, margin=0.05)
    known = outcomes(range(100, 104), [True] * 4, static_4=[False] * 4)
    assert conf.advance(known) is None and conf.answer == "baseline"
    assert [a["confirmed"] for a in conf.attempts] == [False]


def test_the_test_is_the_plain_interval_lower_bound_against_the_margin():
    # 100 pairs, 3 losses and no wins: mean -3 points, lower bound about -6.4: below -5, not confirmed
    conf = Confirmation(["static-5"], first_episode=0, pairs=100, margin=0.05)
    known = outcomes(range(100), [True] * 100, static_5=[False] * 3 + [True] * 97)
    conf.advance(known)
    assert conf.attempts[0]["ci95"][0] < -0.05 and conf.answer == "baseline"
    # at a 10-point margin the same block confirms it
    wide = Confirmation(["static-5"], first_episode=0, pairs=100, margin=0.10)
    wide.advance(known)
    assert wide.answer == "static-5"


@pytest.mark.parametrize("pairs, margin", [(1, 0.05), (10, 0.0), (10, 1.0)])
def test_a_confirmation_with_no_room_to_test_is_refused(pairs, margin):
    with pytest.raises(ValueError, match="pairs|margin"):
        Confirmation(["static-4"], first_episode=0, pairs=pairs, margin=margin)
