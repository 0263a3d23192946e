"""Typed errors of the CAD representation: every reason a source or a vector is not a program.

All derive from :class:`CadError` (a ``ValueError``), which carries a one-line ``reason`` and,
once known, the ``source`` (file) it came from. ``status`` is what a batch report records for it:
``"rejected"`` when the model is well-formed but exceeds DeepCAD's limits (DeepCAD's json2vec
skips it), ``"failed"`` when it cannot be converted at all.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

# Largest magnitude of a length read from a cad_json file (Onshape's metres: 10 km). Beyond it a
# value is an export glitch: quantization would clip it to the grid's edge ("ok" but wrong), and
# the kernel can crash on it when the unquantized model is built.
MAX_JSON_LENGTH = 1e4


def _restore(cls: type, state: dict, reason: str) -> CadError:
    error = cls.__new__(cls)
    Exception.__init__(error, reason)
    error.__dict__.update(state)
    return error


class CadError(ValueError):
    status = "failed"

    def __init__(self, reason: str, *, source: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.source = source

    def __str__(self) -> str:
        return f"{self.source}: {self.reason}" if self.source else self.reason

    def __reduce__(self) -> tuple:
        # Subclasses take other constructor arguments than ``args``; rebuild from the attributes so
        # errors survive the trip back from a worker process.
        return _restore, (type(self), dict(self.__dict__), self.reason)


class LimitExceeded(CadError):
    """The program is larger than DeepCAD's representation allows (``limit`` names the constant)."""

    status = "rejected"

    def __init__(self, limit: str, value: Any, maximum: Any, where: str = "", *,
                 source: str | None = None) -> None:
        place = f" in {where}" if where else ""
        super().__init__(f"{limit} exceeded{place}: {value} > {maximum}", source=source)
        self.limit = limit
        self.value = value
        self.maximum = maximum


class EmptyProgram(CadError):
    """Nothing to extrude: no extrusion at all, or a profile/loop without curves."""


class UnsupportedEntity(CadError):
    """A curve, extent, start or operation type DeepCAD's representation has no code for."""

    def __init__(self, kind: str, name: Any, where: str = "", *, source: str | None = None) -> None:
        place = f" in {where}" if where else ""
        super().__init__(f"unsupported {kind}{place}: {name!r}", source=source)
        self.kind = kind
        self.name = name


class MalformedSource(CadError):
    """A file that cannot be read as the format it claims (bad JSON, missing key, bad value)."""


class InvalidVector(CadError):
    """An (N, 17) array that breaks the program grammar; ``row`` is the offending row when known."""

    def __init__(self, reason: str, row: int | None = None, *, source: str | None = None) -> None:
        super().__init__(reason if row is None else f"row {row}: {reason}", source=source)
        self.row = row


def checked_lengths(values: Iterable[float], what: str) -> None:
    """MalformedSource unless every value is finite and within +-:data:`MAX_JSON_LENGTH`."""
    for value in values:
        if not math.isfinite(value) or abs(value) > MAX_JSON_LENGTH:
            raise MalformedSource(f"{what}: {float(value):.6g} is not a finite length within +-{MAX_JSON_LENGTH:g}")
