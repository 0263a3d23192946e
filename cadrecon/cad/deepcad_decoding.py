"""DeepCAD's own, lenient decoding of any (N, 17) code array, for evaluation.

:meth:`cadrecon.cad.sequence.CADSequence.from_vector` is strict: it rejects every vector that
DeepCAD's encoder could not have written (out-of-range codes, stray rows), which is right for
``cad build``, training data and ``reconstruct``. An evaluation that is to be compared with
DeepCAD's ``evaluation/evaluate_ae_cd.py`` must instead decide "create_CAD failed" exactly where
DeepCAD's ``CADSequence.from_vector`` + ``create_CAD`` fail, and build what they build. This
module repeats their decisions one by one (``cadlib/extrude.py``, ``sketch.py``, ``curves.py``);
the kernel's ``build_solid(..., lenient=True)`` repeats ``create_CAD``'s. The table of every
case where the two decoders differ is ``docs/deepcad-decoding.md``.

Decoding raises :class:`~cadrecon.cad.errors.InvalidVector` (a ``CadError``) where DeepCAD's
decoding raises, and nothing else; any code is otherwise taken at face value (a coordinate of
-1 or 300 is a point off the canvas, an arc flag of 7 is "not 0", i.e. counter-clockwise).
"""

from __future__ import annotations

import numpy as np

from cadrecon.cad.constants import ARC_IDX, CIRCLE_IDX, EOS_IDX, EXT_IDX, LINE_IDX, N_ARGS_SKETCH, ROW_WIDTH, SOL_IDX
from cadrecon.cad.curves import Arc, Circle, Curve, Line
from cadrecon.cad.errors import InvalidVector
from cadrecon.cad.extrude import Extrude
from cadrecon.cad.geometry import ProgramGeom
from cadrecon.cad.plane import CoordSystem
from cadrecon.cad.sketch import Loop, Profile

_EXT_FIRST_COLUMN = 1 + N_ARGS_SKETCH  # theta, phi, gamma, px, py, pz, s, e1, e2, b, u


def _rows(vec) -> np.ndarray:
    """``vec`` as int64 (N, 17). DeepCAD reads ``out_vec`` (an int h5 dataset) with
    ``astype(float)``; anything that is not a 2-D array of integer codes 17 wide cannot come
    from such a file, and fails ``CADSequence.from_vector``'s indexing there."""
    try:
        array = np.asarray(vec)
    except (ValueError, TypeError) as exc:
        raise InvalidVector(f"not an array: {exc}") from exc
    if array.ndim != 2 or array.shape[1] != ROW_WIDTH:
        raise InvalidVector(f"expected an (N, {ROW_WIDTH}) array, got shape {array.shape}")
    if array.dtype.kind == "f":
        if not np.all(np.isfinite(array)) or np.any(array != np.round(array)) or np.any(np.abs(array) >= 2 ** 31):
            raise InvalidVector("entries are not integer codes")
    elif array.dtype.kind not in "iu":
        raise InvalidVector(f"expected integer codes, got dtype {array.dtype}")
    return array.astype(np.int64)


def _curve(row: np.ndarray, start: np.ndarray, index: int) -> Curve:
    """``construct_curve_from_vector``: an arc whose end points coincide (``Arc.from_vector``
    returns None) becomes a zero-length line, which the kernel then skips; any other command
    raises NotImplementedError there."""
    command, end = int(row[0]), row[1:3].copy()
    if command == LINE_IDX:
        return Line(start, end)
    if command == ARC_IDX:
        if np.linalg.norm(end - start) == 0:
            return Line(start, end)
        # a sweep code of 0 divides by sin(0) as in DeepCAD: the arc gets non-finite points,
        # and the kernel fails it before OCCT
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return Arc.from_chord(start, end, int(row[3]), int(row[4]))
    if command == CIRCLE_IDX:
        return Circle(end, int(row[5]))
    raise InvalidVector(f"command {command} inside a loop (DeepCAD: NotImplementedError)", index)


def _loop(rows: np.ndarray, first_row: int) -> Loop:
    """``Loop.from_vector``: the first curve starts at the last row's (x, y), whatever it is."""
    start = rows[-1, 1:3].copy()
    curves = []
    for k, row in enumerate(rows):
        curves.append(_curve(row, start, first_row + k))
        start = row[1:3].copy()
    with np.errstate(invalid="ignore", over="ignore"):
        return Loop.from_curves(curves)


def _profile(rows: np.ndarray, first_row: int) -> Profile:
    """``Profile.from_vector`` of a block's rows before its Ext (the first is SOL): cut at the
    first EOS, split at SOL rows, keep the loops with at least one row. A profile without loops
    fails in ``create_profile_face`` (``all_loops[0]``); it fails here instead."""
    commands = rows[:, 0]
    eos = np.flatnonzero(commands == EOS_IDX)
    end = int(eos[0]) if eos.size else len(rows)
    bounds = np.flatnonzero(commands[:end] == SOL_IDX).tolist() + [end]
    loops = [_loop(rows[a + 1:b], first_row + a + 1) for a, b in zip(bounds[:-1], bounds[1:]) if b > a + 1]
    if not loops:
        raise InvalidVector("sketch has no curves (DeepCAD: IndexError in create_profile_face)", first_row)
    with np.errstate(invalid="ignore", over="ignore"):
        return Profile.from_loops(loops)


def _extrude(block: np.ndarray, first_row: int) -> Extrude:
    """``Extrude.from_vector``: the block must start with SOL (an assert there); operation and
    extent type are kept as they are, for ``create_CAD`` to interpret."""
    if block[0, 0] != SOL_IDX:
        raise InvalidVector(f"sketch-extrude block starts with command {block[0, 0]}, not SOL "
                            "(DeepCAD: AssertionError in Extrude.from_vector)", first_row)
    theta, phi, gamma, px, py, pz, size, e1, e2, operation, extent_type = (
        int(v) for v in block[-1, _EXT_FIRST_COLUMN:])
    return Extrude(_profile(block[:-1], first_row), CoordSystem.from_codes(theta, phi, gamma), operation,
                   extent_type, e1, e2, np.array([px, py, pz], dtype=np.int64), size, is_quantized=True)


def deepcad_program(vec) -> list[Extrude]:
    """The extrusions DeepCAD's ``CADSequence.from_vector(vec, is_numerical=True)`` decodes:
    one block per Ext row, from the row after the previous Ext; rows after the last Ext are
    ignored. No Ext row at all fails (``create_CAD`` indexes ``seq[0]``)."""
    rows = _rows(vec)
    ends = np.flatnonzero(rows[:, 0] == EXT_IDX)
    if not ends.size:
        raise InvalidVector("no Ext row (DeepCAD: IndexError in create_CAD)")
    starts = np.concatenate([[0], ends[:-1] + 1])
    return [_extrude(rows[a:b + 1], int(a)) for a, b in zip(starts, ends)]


def deepcad_geometry(vec) -> ProgramGeom:
    """``vec`` as kernel geometry by DeepCAD's decoding; build it with ``build_solid(...,
    lenient=True)``. Module level so worker processes can unpickle it as a job's decoder."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return [extrude.to_geometry() for extrude in deepcad_program(vec)]


def build_prediction(vec, strict: bool = False):
    """A predicted vector -> :class:`~cadrecon.cad.kernel.BuildResult`, as an evaluation decides
    it: DeepCAD's decoding and ``create_CAD`` (default), or with ``strict`` the strict decoder
    (:meth:`CADSequence.from_vector`) and kernel. Raises CadError where the chosen decoding
    fails ("create_CAD failed")."""
    from cadrecon.cad.kernel import build_solid
    from cadrecon.cad.sequence import vector_geometry

    if strict:
        return build_solid(vector_geometry(vec))
    return build_solid(deepcad_geometry(vec), lenient=True)
