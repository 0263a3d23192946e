"""The ``cadrecon`` entry point: usage, unknown commands, and bad tool-command input as usage
errors that name the value or file (exit 2, no traceback)."""

from __future__ import annotations

import pytest

from cadrecon.cli import main


def test_usage_lists_every_command(capsys) -> None:
    main([])
    usage = capsys.readouterr().out
    for command in ("fit", "test", "cad", "render", "data", "eval", "quickstart", "sweep", "report", "reconstruct"):
        assert f"  {command}" in usage


def test_an_unknown_command_is_a_usage_error(capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["frobnicate"])
    assert exit_.value.code == 2 and "unknown command 'frobnicate'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["data", "build", "--source", "synth", "-o", "OUT"], "--source synth needs -n"),
    (["cad", "build", "no/such/folder", "-o", "OUT"], "no such file or folder: no/such/folder"),
])
def test_bad_tool_input_is_a_usage_error_naming_it(argv, message, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"cadrecon {argv[0]}: error: " in err and message in err
    assert "Traceback" not in err
