"""Progress on long work (fasa.progress): tqdm's bar on a terminal, plain lines at most every few seconds elsewhere."""

from __future__ import annotations

import io

from fasa.progress import LineProgress, progress


def test_off_a_terminal_progress_is_plain_lines_not_redraws(monkeypatch):
    out = io.StringIO()
    bar = LineProgress(total=10, desc="eval PickCube-v1", unit="ep", file=out, every=0.0)
    bar.set_postfix({"schedule:PickCube-v1-ddim-16": "95%"})
    for _ in range(3):
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 4 and "\r" not in out.getvalue()  # one line per update (every=0) and one at the end
    assert lines[-1].startswith("eval PickCube-v1: 3/10 ep") and "[schedule:PickCube-v1-ddim-16=95%]" in lines[-1]


def test_lines_come_at_most_every_interval():
    out = io.StringIO()
    bar = LineProgress(total=1000, desc="tune", file=out, every=3600.0)
    for _ in range(500):
        bar.update(1)
    assert out.getvalue() == ""  # nothing within the interval
    bar.close()
    assert out.getvalue().count("\n") == 1 and "500/1000" in out.getvalue()


def test_a_terminal_gets_tqdm_and_a_pipe_gets_lines(monkeypatch):
    import sys

    from tqdm import tqdm

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    assert isinstance(progress(total=3, desc="x"), LineProgress)
    assert isinstance(progress(total=3, desc="x", disable=True), tqdm)
