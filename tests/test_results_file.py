"""The results file: damaged lines anywhere are set aside, good records all kept, one writer at a time."""

import json
import logging

import pytest

from needle_opt.experiments import results_file
from needle_opt.errors import InvalidInputError


def _write(path, lines):
    path.write_bytes(b"".join(lines))


def _line(key, **extra):
    return (json.dumps({"_key": key, **extra}) + "\n").encode()


def test_a_damaged_line_in_the_middle_keeps_every_good_record_and_is_set_aside(tmp_path, caplog):
    file = tmp_path / "r.jsonl"
    good = [_line(f"k{i}", value=i) for i in range(24)]
    damaged = b'{"_key": "k99", "val\n'
    _write(file, good[:10] + [damaged] + good[10:])
    with caplog.at_level(logging.WARNING, logger="needle_opt.experiments.results_file"):
        result = results_file.repair(file)
    assert [r["_key"] for r in result.records] == [f"k{i}" for i in range(24)]
    assert result.bad == [(11, damaged)]
    assert file.read_bytes() == b"".join(good)  # good lines byte for byte, the bad one gone
    assert (tmp_path / "r.jsonl.bad").read_bytes() == damaged
    assert "line 11" in caplog.text and "r.jsonl.bad" in caplog.text


@pytest.mark.parametrize(
    "bad",
    [b"\xff\xfe garbage \x80\n", b"[1, 2, 3]\n", b'{"no_key": 1}\n', b'{"_key": 5}\n', b"NaN\n", b'{"_key": "torn'],
    ids=["invalid utf-8", "not an object", "no key", "non-string key", "bare nan", "torn end"],
)
def test_every_kind_of_unreadable_line_is_set_aside_without_crashing(tmp_path, bad):
    file = tmp_path / "r.jsonl"
    lines = [_line("a"), bad, _line("b")] if bad.endswith(b"\n") else [_line("a"), _line("b"), bad]
    _write(file, lines)
    result = results_file.repair(file)
    assert [r["_key"] for r in result.records] == ["a", "b"]
    assert len(result.bad) == 1
    assert results_file.read(file).bad == []  # repaired: a second read is clean
    assert (tmp_path / "r.jsonl.bad").read_bytes().rstrip(b"\n") == bad.rstrip(b"\n")


def test_a_repeated_key_keeps_the_first_record(tmp_path):
    file = tmp_path / "r.jsonl"
    _write(file, [_line("a", v=1), _line("a", v=2), _line("b")])
    result = results_file.repair(file)
    assert [(r["_key"], r.get("v")) for r in result.records] == [("a", 1), ("b", None)]


def test_reading_never_modifies_and_a_missing_file_is_empty(tmp_path):
    file = tmp_path / "r.jsonl"
    assert results_file.read(file).records == []
    _write(file, [_line("a"), b"oops\n"])
    before = file.read_bytes()
    assert len(results_file.read(file).bad) == 1
    assert file.read_bytes() == before


def test_a_second_writer_is_refused_with_a_clear_message(tmp_path):
    file = tmp_path / "r.jsonl"
    with results_file.lock(file):
        with pytest.raises(results_file.ResultsBusyError, match="being written by another run") as info:
            with results_file.lock(file):
                pass
        assert isinstance(info.value, InvalidInputError)
    with results_file.lock(file):  # released on exit
        pass
