"""Issue 23: every bad input refused in one line, before work: a stalled ``pipe:`` source, frames
of mixed sizes, checkpoints that are not checkpoints, unknown registry names and config errors,
silent accepts (empty builds, stills named .mp4, over-long result arrays, zero points), impossible
``.npy`` headers, a bad ``cad build`` rerun, a finished run resumed over damaged shards. Each test
fails on the code before the issue; all are fast (tiny inputs)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_data_values import SIZE, sample_members

from cadrecon.cli import main
from cadrecon.data.reading import RemoteOptions, ShardError, decode_sample, iter_shard_samples, read_url
from cadrecon.data.sample_job import encode_png


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """``cadrecon ARGV`` in this process -> (exit status, stderr)."""
    try:
        main(argv)
        code = 0
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    return code, capsys.readouterr().err


def one_error_line(err: str, command: str) -> str:
    """The single ``cadrecon COMMAND: error:`` line of ``err`` (no traceback, no usage)."""
    assert "Traceback" not in err and "usage:" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith(f"cadrecon {command}: error: ")]
    assert len(lines) == 1, err[-3000:]
    return lines[0]


# ------------------------------------------------------------------ 1. pipe: sources are bounded
@pytest.mark.timeout(30)
@pytest.mark.parametrize("command", ["sleep 60", "printf x; sleep 60"])
def test_a_stalled_pipe_command_times_out_naming_the_command_and_timeout(command):
    remote = RemoteOptions(timeout_s=0.3)
    start = time.monotonic()
    with pytest.raises(ShardError, match=rf"'{command}' sent nothing for 0.3 s \(--data.remote_timeout"):
        read_url(f"pipe:{command}", remote)  # as the manifest is read
    with pytest.raises(ShardError, match=r"sent nothing for 0.3 s"):
        list(iter_shard_samples(f"pipe:{command}", None, remote))  # mid-shard
    assert time.monotonic() - start < 20  # bounded, not sleep's 60 s


def test_a_pipe_command_that_works_is_read_whole():
    assert read_url("pipe:printf 'a%.0s' $(seq 100000)", RemoteOptions(timeout_s=5)) == b"a" * 100000


# ---------------------------------------------------------- 5. frames of another size in a shard
def test_a_frame_of_another_size_names_the_shard_sample_and_member():
    raw = dict(sample_members(0))
    raw["002.png"] = encode_png(np.zeros((SIZE + 6, SIZE, 3), np.uint8))
    raw.update({"__url__": "shards/train-000000.tar", "__key__": "m000"})
    with pytest.raises(ShardError, match=r"sample shards/train-000000.tar:m000: member 002.png is 28x34 pixels, "
                                         r"member 000.png 28x28"):
        decode_sample(raw)
    assert decode_sample(raw, frames=[0, 1]).images.shape == (2, SIZE, SIZE, 3)  # the other frames still load
