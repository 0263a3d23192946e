"""The one error type of ``cadrecon reconstruct``: a bad input, named in the message."""

from __future__ import annotations


class ReconstructError(ValueError):
    """An input that cannot be used (image, video, camera file, checkpoint, option value).

    The message names the file or the value and says what is wrong with it; the command prints
    it and exits with status 2, like a usage error.
    """
