"""cadrecon.io: one error type naming the file for every reader, writers that never leave half a file."""

from __future__ import annotations

import json
import os

import pytest

from cadrecon.errors import EXIT_USAGE, usage_errors
from cadrecon.io import DocumentError, read_json, read_yaml, temporaries, write_atomic, write_json_atomic


@pytest.mark.parametrize("reader, content, message", [
    (read_json, None, "does not exist"),
    (read_json, "{not json", r"is not valid JSON \(line 1: Expecting property name"),
    (read_json, "[1, 2]", "must hold a JSON object, got list"),
    (read_json, "[" * 100000 + "]" * 100000, "JSON nested too deeply"),
    (read_json, b"\xff\xfe{}", "cannot be read"),
    (read_yaml, None, "does not exist"),
    (read_yaml, "a: [1, 2", "is not valid YAML"),
    (read_yaml, "- 1\n- 2\n", "must hold a mapping, got list"),
    (read_yaml, "", "must hold a mapping, got NoneType"),
])
def test_a_bad_document_is_one_error_naming_the_file_and_the_problem(tmp_path, reader, content, message):
    path = tmp_path / "doc.txt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(DocumentError, match=message) as error:
        reader(path, what="settings file")
    assert str(error.value).startswith(f"settings file {path}")


def test_a_callers_error_class_is_raised_with_the_same_message(tmp_path):
    class ManifestError(DocumentError):
        pass

    with pytest.raises(ManifestError, match=r"manifest .*missing\.json does not exist"):
        read_json(tmp_path / "missing.json", "manifest", ManifestError)


def test_a_document_error_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info, usage_errors("cadrecon x"):
        read_json(tmp_path / "gone.json")
    assert exit_info.value.code == EXIT_USAGE
    assert "gone.json does not exist" in capsys.readouterr().err


def test_readers_return_the_mapping(tmp_path):
    (tmp_path / "a.json").write_text('{"x": [1, 2.5, null]}')
    (tmp_path / "a.yaml").write_text("x:\n  - 1\n  - b\n")
    assert read_json(tmp_path / "a.json") == {"x": [1, 2.5, None]}
    assert read_yaml(tmp_path / "a.yaml") == {"x": [1, "b"]}


def test_a_write_that_fails_before_the_rename_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    write_json_atomic(path, {"status": "ok"})

    def crash(source, target):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk gone"):
        write_json_atomic(path, {"status": "half"})
    assert json.loads(path.read_text()) == {"status": "ok"}
    assert temporaries(path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


def test_a_write_interrupted_mid_stream_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "prior.json"
    write_atomic(path, b"old")

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, "new")
    assert path.read_bytes() == b"old" and temporaries(path) == []


def test_json_is_strict_sorted_on_request_and_folders_are_created(tmp_path):
    path = tmp_path / "a" / "b" / "metrics.json"
    write_json_atomic(path, {"b": float("nan"), "a": [float("inf"), 1.5, (2, -float("inf"))]}, sort_keys=True)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text and text.endswith("\n")
    assert json.loads(text) == {"a": [None, 1.5, [2, None]], "b": None}
    assert text.index('"a"') < text.index('"b"') and text.startswith('{\n  "a"')


def test_temporaries_finds_what_a_killed_writer_left(tmp_path):
    path = tmp_path / "manifest.json"
    left = tmp_path / f".manifest.json.{os.getpid() + 1}.tmp"
    left.write_text("{")
    (tmp_path / ".other.json.1.tmp").write_text("{")
    assert temporaries(path) == [left]
