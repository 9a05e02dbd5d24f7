"""Result files: atomic JSON, and JSON lines of which only a torn last line may be dropped."""

import json

import pytest

from fasa.errors import UsageError
from fasa.io import (
    CorruptLinesError,
    append_json_line,
    drop_torn_tail,
    read_json_lines,
    read_json_object,
    write_json_atomic,
)


def test_atomic_json_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "summary.json"
    write_json_atomic(path, {"a": 1})
    write_json_atomic(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_a_torn_last_line_is_dropped(tmp_path):
    path = tmp_path / "episodes.jsonl"
    with path.open("a") as file:
        append_json_line(file, {"episode": 0})
        append_json_line(file, {"episode": 1})
    path.write_text(path.read_text() + '{"episode": 2, "su')
    records, torn = read_json_lines(path)
    assert records == [{"episode": 0}, {"episode": 1}] and torn
    drop_torn_tail(path, records)
    assert read_json_lines(path) == ([{"episode": 0}, {"episode": 1}], False)


def test_a_bad_line_in_the_middle_is_an_error_and_the_file_is_kept(tmp_path):
    path = tmp_path / "episodes.jsonl"
    text = '{"episode": 0}\n{"episo\n{"episode": 2}\n'
    path.write_text(text)
    with pytest.raises(CorruptLinesError, match=r"episodes.jsonl, line 2"):
        read_json_lines(path)
    assert path.read_text() == text
    # a complete last line that is not JSON was not torn by a kill: also an error
    path.write_text('{"episode": 0}\n[1, 2]\n')
    with pytest.raises(CorruptLinesError, match="line 2"):
        read_json_lines(path)


def test_missing_file_reads_as_empty(tmp_path):
    assert read_json_lines(tmp_path / "none.jsonl") == ([], False)


def test_json_object_errors_name_the_file(tmp_path):
    with pytest.raises(UsageError, match="file not found"):
        read_json_object(tmp_path / "config.json")
    (tmp_path / "config.json").write_text("[1]")
    with pytest.raises(UsageError, match="expected a JSON object"):
        read_json_object(tmp_path / "config.json")
    (tmp_path / "config.json").write_text("{")
    with pytest.raises(UsageError, match="not valid JSON"):
        read_json_object(tmp_path / "config.json")


def test_an_unterminated_last_line_is_torn_even_when_it_parses(tmp_path):
    # a kill can cut a record right after a closing brace of a nested value: valid JSON, no newline
    path = tmp_path / "episodes.jsonl"
    path.write_text('{"episode": 0}\n{"episode": 1}')
    records, torn = read_json_lines(path)
    assert records == [{"episode": 0}] and torn
