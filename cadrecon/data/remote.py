"""Opening a shard or manifest URL with bounded waits: a local path or ``file:`` URL as a file,
``http(s)://`` through ``curl`` (connection and stall timeouts, retries), a ``pipe:`` command
through :class:`TimedPipe` (the same stall timeout), anything else through webdataset's ``gopen``.
A stalled, dead or failing source is a :class:`ShardError` naming it, never a hang."""

from __future__ import annotations

import contextlib
import os
import re
import select
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse
from urllib.request import url2pathname

from webdataset import utils as webdataset_utils
from webdataset.gopen import Pipe, gopen, set_options


class ShardError(RuntimeError):
    """A shard that cannot be read; the message names the shard (and the sample)."""


@dataclass(frozen=True)
class RemoteOptions:
    """How remote shards are fetched: curl gives up on a connection after ``timeout_s`` and on
    a transfer that moves no byte for ``timeout_s``; ``retries`` retries transient failures
    (timeouts, HTTP 5xx) before any byte arrived."""

    timeout_s: float = 30.0
    retries: int = 2


def _local_path(text: str) -> Path | None:
    """The local path of a plain path or ``file:`` URL; None for a remote URL or command."""
    if text.startswith("file:"):
        return Path(url2pathname(urlparse(text).path))
    if text.startswith("pipe:") or re.match(r"[A-Za-z][A-Za-z0-9+.-]*://", text):
        return None
    return Path(text)


# curl's exit codes a user meets, in words
CURL_FAILURES = {6: "host not found", 7: "connection refused", 18: "transfer cut short", 22: "HTTP error",
                 28: "timed out", 52: "empty reply from the server", 56: "connection lost"}


class PipeStalled(OSError):
    """A ``pipe:`` command sent no byte for the remote timeout."""


class TimedPipe(Pipe):
    """The output of a ``pipe:`` command with the same bound as HTTP: a read that waits
    ``timeout_s`` without a byte arriving raises :class:`PipeStalled`, naming the command and
    the timeout (``--data.remote_timeout``). The command runs in its own process group, so that
    closing the stream stops everything it started. Reads may be short (tar_stream completes them)."""

    def __init__(self, command: str, timeout_s: float) -> None:
        super().__init__(command, mode="rb", shell=True, bufsize=0, timeout=timeout_s, ignore_status=[141],
                         start_new_session=True)
        self.command = command

    def _wait_readable(self) -> None:
        ready, _, _ = select.select([self.stream], [], [], self.timeout)
        if not ready:
            raise PipeStalled(f"the command {self.command!r} sent nothing for {self.timeout:g} s "
                              f"(--data.remote_timeout={self.timeout:g})")

    def read(self, size: int | None = -1) -> bytes:
        if size is not None and size >= 0:
            self._wait_readable()
            data = os.read(self.stream.fileno(), size) if size else b""
        else:
            chunks = []
            while True:
                self._wait_readable()
                chunk = os.read(self.stream.fileno(), 1 << 20)
                if not chunk:
                    break
                chunks.append(chunk)
            data = b"".join(chunks)
        self.check_status()
        return data


def open_url(url: str, remote: RemoteOptions = RemoteOptions()) -> Any:
    """A readable binary stream of ``url``: a local path or ``file:`` URL, ``pipe:`` command,
    ``http(s)://`` (curl with bounded timeouts) or any other scheme webdataset's gopen knows."""
    if re.match(r"(?i)https?://", url):
        command = ["curl", "--fail", "--silent", "--show-error", "--location",
                   "--connect-timeout", f"{remote.timeout_s:g}", "--speed-limit", "1",
                   "--speed-time", f"{max(1, round(remote.timeout_s))}", "--retry", str(remote.retries),
                   "--retry-delay", "1", "--", url]
        # 141/23: curl stopped by a reader that closed the stream early (a finished epoch)
        return Pipe(command, mode="rb", bufsize=1 << 16, timeout=remote.timeout_s,
                              ignore_status=[141, 23], stderr=subprocess.PIPE)
    local = _local_path(url)
    if local is not None:  # a file, whatever webdataset's security setting says of URLs
        return open(local, "rb")
    if url.startswith("pipe:"):
        if webdataset_utils.enforce_security:
            raise ValueError("pipe: URLs are refused while webdataset's enforce_security is set")
        return TimedPipe(url[5:], remote.timeout_s)
    stream = gopen(url, "rb")
    set_options(stream, timeout=remote.timeout_s)
    return stream


def _close(stream: Any) -> None:
    """Close ``stream``; a command still running (its output no longer wanted) is stopped."""
    if isinstance(stream, Pipe):
        stream.stream.close()
        if stream.proc.poll() is None:
            if isinstance(stream, TimedPipe):  # the shell and every command it started
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(stream.proc.pid, signal.SIGKILL)
            stream.proc.kill()
        stream.proc.wait()
    else:
        stream.close()


def _stream_failure(stream: Any, wait_s: float | None = None) -> str | None:
    """Why a pipe's command failed (its exit status and curl's own message), None if it did not
    or is still running after ``wait_s`` (default: the stream's timeout)."""
    if not isinstance(stream, Pipe):
        return None
    try:
        status = stream.proc.wait(stream.timeout if wait_s is None else wait_s)
    except subprocess.TimeoutExpired:
        return None if wait_s is not None else \
            f"the command did not end within {stream.timeout:g} s (--data.remote_timeout={stream.timeout:g})"
    if status in stream.ignore_status:
        return None
    said = ""
    if stream.proc.stderr is not None:
        said = stream.proc.stderr.read().decode(errors="replace").strip().splitlines()
        said = f": {said[-1]}" if said else ""
    is_curl = isinstance(stream.args[0][0], list) and stream.args[0][0][0] == "curl"
    what = f"curl exit {status} ({CURL_FAILURES[status]})" if is_curl and status in CURL_FAILURES \
        else f"the command exited with status {status}"
    return what + said


def read_url(url: str, remote: RemoteOptions = RemoteOptions()) -> bytes:
    """The whole content of ``url``; raises ShardError naming it."""
    try:
        stream = open_url(url, remote)
    except (OSError, ValueError) as error:  # ValueError: a scheme or mode gopen refuses
        raise ShardError(f"cannot open {url}: {error}") from error
    try:
        data = stream.read()
    except PipeStalled as error:  # still running: no use waiting for its exit status
        data, failure = b"", f"{error}"
    except OSError as error:
        data, failure = b"", _stream_failure(stream) or f"{error}"
    else:
        failure = _stream_failure(stream)
    _close(stream)
    if failure:
        raise ShardError(f"cannot read {url}: {failure}")
    return data
