"""A CAD program: DeepCAD's ``CADSequence``, a series of sketch-extrudes.

The two DeepCAD pipelines, without their in-place mutation (every step returns a new object)::

    json2vec:     CADSequence.from_dict(d).normalized().quantized().to_vector()
    json2pc:      CADSequence.from_dict(d).normalized().to_geometry()        (unquantized solid)
    vec2CADsolid: CADSequence.from_vector(vec).to_geometry()

DeepCAD's names map as ``normalize`` -> :meth:`normalized`, ``numericalize`` -> :meth:`quantized`,
``denumericalize`` -> done inside :meth:`to_geometry`. Decoding (``from_vector``) puts curves and
loops in DeepCAD's canonical order, as DeepCAD's decoder does, so ``from_vector(v).to_vector()``
is the identity exactly on canonical vectors (those DeepCAD's encoder can produce) and
canonicalizes any other valid vector. One exception, DeepCAD's too: a loop whose orientation test
ties (a zero cross product at its start vertex, e.g. a zero-area loop of collinear points) is
reversed by every decoding, so its rows alternate between the two orientations (``sketch._canonical_curve_order``).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from cadrecon.cad.constants import ALL_COMMANDS, EOS_VEC, EXT_IDX, MAX_N_EXT, MAX_TOTAL_LEN, NORM_FACTOR, ROW_WIDTH
from cadrecon.cad.errors import CadError, EmptyProgram, InvalidVector, LimitExceeded, MalformedSource
from cadrecon.cad.extrude import Extrude
from cadrecon.cad.geometry import ProgramGeom

# Larger magnitudes cannot be codes and may not survive a cast to int64.
_MAX_ABS_ENTRY = 2 ** 31


def program_rows(vec) -> np.ndarray:
    """A copy of ``vec`` as an int64 (N, 17) array, or InvalidVector.

    Float arrays (DeepCAD's evaluation passes ``out_vec.astype(float)``) must hold integers.
    """
    try:
        array = np.asarray(vec)
    except (ValueError, TypeError) as exc:
        raise InvalidVector(f"not an array: {exc}") from exc
    if array.ndim != 2 or array.shape[1] != ROW_WIDTH or array.shape[0] == 0:
        raise InvalidVector(f"expected an (N, {ROW_WIDTH}) array with N >= 1, got shape {array.shape}")
    if array.dtype.kind not in "iuf":
        raise InvalidVector(f"expected integer codes, got dtype {array.dtype}")
    if array.dtype.kind == "f":
        finite = np.isfinite(array)
        if not finite.all():
            raise InvalidVector("non-finite entry", int(np.argwhere(~finite)[0, 0]))
        bad = (np.abs(array) >= _MAX_ABS_ENTRY) | (array != np.round(array))
        if bad.any():
            raise InvalidVector("entry is not an integer code", int(np.argwhere(bad)[0, 0]))
    rows = array.astype(np.int64)  # always a copy: decoding never aliases the caller's array
    commands = rows[:, 0]
    bad = (commands < 0) | (commands >= len(ALL_COMMANDS))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InvalidVector(f"command code {commands[row]} (valid: 0..{len(ALL_COMMANDS) - 1})", row)
    return rows


@contextmanager
def _attributed(source: str | None) -> Iterator[None]:
    """Name ``source`` in any CadError raised inside, unless it already names one."""
    try:
        yield
    except CadError as error:
        if error.source is None:
            error.source = source
        raise


@dataclass(frozen=True, eq=False)
class CADSequence:
    """At least one extrusion; ``bbox`` = [max_point, min_point] of the final solid (JSON only);
    ``source`` (a file name, when known) is named in the errors of every later step."""

    extrudes: tuple
    bbox: np.ndarray | None = None  # (2, 3)
    source: str | None = None

    def __post_init__(self) -> None:
        if not self.extrudes:
            raise EmptyProgram("no extrusion")

    def __len__(self) -> int:
        return len(self.extrudes)

    @property
    def is_quantized(self) -> bool:
        return all(extrude.is_quantized for extrude in self.extrudes)

    @staticmethod
    def from_dict(data: dict, source: str | None = None) -> CADSequence:
        """A DeepCAD ``cad_json`` dict; ``source`` (a file name) is attached to any error."""
        with _attributed(source):
            try:
                items, properties = data["sequence"], data["properties"]
                box = properties["bounding_box"]
                bbox = np.array([[float(box[corner][axis]) for axis in "xyz"]
                                 for corner in ("max_point", "min_point")])
                extrudes = []
                for item in items:
                    if item.get("type") == "ExtrudeFeature":
                        extrudes.extend(Extrude.from_dict(data, item["entity"]))
            except CadError:
                raise
            except (KeyError, TypeError, AttributeError, IndexError, ValueError) as exc:
                raise MalformedSource(f"unexpected cad_json structure: {type(exc).__name__} {exc}") from exc
            if not extrudes:
                raise EmptyProgram("no extrusion (no ExtrudeFeature, or every one has 'profiles': [])")
            return CADSequence(tuple(extrudes), bbox, source)

    @staticmethod
    def from_vector(vec, source: str | None = None) -> CADSequence:
        """Decode an (N, 17) vector as DeepCAD's ``CADSequence.from_vector(vec, is_numerical=True)``.

        Blocks end at Ext rows and must start with SOL; rows after the last Ext are ignored, as
        are rows after an EOS inside a block. Raises InvalidVector for anything DeepCAD could not
        decode, and for used arguments outside their code range (-1 included), arc sweep 0 and
        circle radius 0 (no geometry). The input is never modified.
        """
        with _attributed(source):
            rows = program_rows(vec)
            ends = np.flatnonzero(rows[:, 0] == EXT_IDX)
            if not ends.size:
                raise InvalidVector("no Ext row: a program needs at least one sketch-extrude block")
            starts = np.concatenate([[0], ends[:-1] + 1])
            extrudes = tuple(Extrude.from_vector(rows[a:b + 1], int(a)) for a, b in zip(starts, ends))
        return CADSequence(extrudes, source=source)

    def normalized(self, size: float = 1.0) -> CADSequence:
        """Scale about the world origin (no centering) so that max |bbox coordinate| = 0.75 * size."""
        if self.bbox is None:
            raise ValueError("normalized() needs the JSON bounding box")
        extent = np.max(np.abs(self.bbox))
        if not np.isfinite(extent) or extent <= 0:
            raise MalformedSource(f"degenerate bounding box {self.bbox.tolist()}", source=self.source)
        scale = size * NORM_FACTOR / extent
        return CADSequence(tuple(e.transformed(0.0, scale) for e in self.extrudes), self.bbox * scale, self.source)

    def quantized(self) -> CADSequence:
        """256-level codes of every argument (DeepCAD's ``numericalize``); call on a normalized sequence."""
        with _attributed(self.source):
            extrudes = tuple(e.quantized(f"extrusion {i}") for i, e in enumerate(self.extrudes))
        return CADSequence(extrudes, self.bbox, self.source)

    def to_vector(self) -> np.ndarray:
        """(N, 17) int64 ending with one EOS row, unpadded like DeepCAD's ``cad_vec`` files.

        Raises LimitExceeded where DeepCAD's ``to_vector`` returns None or json2vec skips the
        model: more than MAX_N_EXT extrusions, MAX_N_LOOPS loops in a profile, MAX_N_CURVES rows
        in a loop, or MAX_TOTAL_LEN rows in all.
        """
        if not self.is_quantized:
            raise ValueError("to_vector needs a quantized sequence (call quantized() first)")
        with _attributed(self.source):
            if len(self.extrudes) > MAX_N_EXT:
                raise LimitExceeded("MAX_N_EXT", len(self.extrudes), MAX_N_EXT, "sequence (extrusions)")
            blocks = [e.to_vector(f"extrusion {i}") for i, e in enumerate(self.extrudes)]
            vec = np.concatenate(blocks + [EOS_VEC[np.newaxis].astype(np.int64)], axis=0)
            if len(vec) > MAX_TOTAL_LEN:
                raise LimitExceeded("MAX_TOTAL_LEN", len(vec), MAX_TOTAL_LEN, "vector (rows, EOS included)")
        return vec

    def to_geometry(self) -> ProgramGeom:
        """The executable geometry, as DeepCAD's ``create_CAD`` sees this sequence."""
        return [extrude.to_geometry() for extrude in self.extrudes]


def vector_geometry(vec: np.ndarray) -> ProgramGeom:
    """A quantized (N, 17) vector as kernel geometry (DeepCAD's ``vec2CADsolid`` path); module
    level so worker processes can unpickle it as a build job's ``convert``."""
    return CADSequence.from_vector(vec).to_geometry()
