"""Where cadrecon's log messages go when it runs as a command."""

from __future__ import annotations

import logging
import sys

FORMAT = "%(levelname)s %(name)s: %(message)s"


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler writing to whatever ``sys.stderr`` is at the time of each message (a
    caller that redirects stderr, as a test capturing it does, gets the messages there)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ sets it
        pass


def log_to_stderr(level: int = logging.INFO) -> None:
    """Show the ``cadrecon.*`` loggers' messages on stderr.

    The handler goes on the ``cadrecon`` logger, not the root: Lightning prints its own messages
    through a handler of its own, and a root handler would show every one of them twice.
    Idempotent, so every command can call it.
    """
    logger = logging.getLogger("cadrecon")
    logger.setLevel(level)
    if not any(getattr(handler, "cadrecon_stderr", False) for handler in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter(FORMAT))
        handler.cadrecon_stderr = True
        logger.addHandler(handler)
