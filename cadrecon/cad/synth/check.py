"""The kernel check every synthetic program passes before it is accepted."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cadrecon.cad.constants import (
    JOIN,
    NEW_BODY,
)
from cadrecon.cad.curves import Arc, Line
from cadrecon.cad.sequence import CADSequence
from cadrecon.cad.synth.config import ProgramRejected
from cadrecon.cad.synth.geometry import HALF_CUBE, TICK

MIN_BODY_VOLUME = 1e-3  # normalized units^3; the smallest base drawn is about 0.01
MIN_FEATURE_VOLUME = (4 * TICK) ** 3  # a step changing less than a 4-code cube of material does nothing visible
EXTREME_TOLERANCE = 3 * TICK  # quantization moves the solid's extreme by up to about two codes


@dataclass(frozen=True)
class ProgramCheck:
    """What the check measured: the volume after each extrusion and the largest |coordinate|."""

    volumes: tuple[float, ...]
    extreme: float


def _bounding_box(shape) -> np.ndarray:
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    return np.array(box.Get()).reshape(2, 3)


def check_buildable(vec: np.ndarray) -> ProgramCheck:
    """Decode ``vec`` and require what a synthetic program promises, else ProgramRejected.

    * decoding and re-encoding gives ``vec`` back (it is canonical), and no curve has shrunk to
      zero length on the quantized canvas (a row that draws nothing);
    * every extrusion builds with the kernel into one valid solid with closed wires and a valid
      profile face (``build_solid`` of that extrusion alone);
    * after every boolean the body is one solid; the first extrusion has a real volume and each
      later one changes it as its boolean should: a join or new body adds, a cut or an intersect
      removes, at least ``MIN_FEATURE_VOLUME`` (a cut that misses or a join swallowed by the
      body is rejected); the final body is BRepCheck-valid;
    * the solid's largest |coordinate| is 0.75 (DeepCAD's normalization), within
      ``EXTREME_TOLERANCE``.

    The body is built step by step with the kernel's booleans in the kernel's order, so it is the
    shape ``build_solid(program)`` makes, at the cost of one boolean per step instead of a
    rebuild of every prefix.
    """
    from cadrecon.cad.constants import EXTRUDE_OPERATIONS
    from cadrecon.cad.kernel import KernelError, apply_boolean, build_solid, count_solids, is_valid, shape_volume

    sequence = CADSequence.from_vector(vec)
    if not np.array_equal(sequence.to_vector(), vec):
        raise ProgramRejected("not canonical: decoding and re-encoding changes the vector")
    for k, extrude in enumerate(sequence.extrudes):
        for curve in (c for loop in extrude.profile.loops for c in loop.curves):
            if (isinstance(curve, Line) and np.array_equal(curve.start, curve.end)) or \
                    (isinstance(curve, Arc) and curve.degenerate):
                raise ProgramRejected(f"extrusion {k}: a {type(curve).__name__} of zero length after quantization")
    volumes: list[float] = []
    body = None
    for k, extrusion in enumerate(sequence.to_geometry()):
        where = f"extrusion {k} ({EXTRUDE_OPERATIONS[extrusion.operation]})"
        try:
            tool = build_solid([extrusion])
            if not tool.ok:
                raise ProgramRejected(f"{where}: {tool.reason}")
            body = tool.shape if body is None else apply_boolean(extrusion.operation, body, tool.shape, where)
        except KernelError as error:
            raise ProgramRejected(f"{where}: {error.reason}") from error
        n_solids = count_solids(body)
        if n_solids != 1:
            raise ProgramRejected(f"{where}: {n_solids} solids instead of 1")
        volume = abs(shape_volume(body))
        if k == 0:
            if volume < MIN_BODY_VOLUME:
                raise ProgramRejected(f"{where}: body volume {volume:.2e} < {MIN_BODY_VOLUME:g}")
        else:
            change = volume - volumes[-1]
            adds = extrusion.operation in (NEW_BODY, JOIN)
            if (change if adds else -change) < MIN_FEATURE_VOLUME:
                raise ProgramRejected(f"{where}: {'adds' if adds else 'removes'} only {abs(change):.2e} of volume")
        volumes.append(volume)
    if not is_valid(body):
        raise ProgramRejected("BRepCheck reports the solid invalid")
    extreme = float(np.max(np.abs(_bounding_box(body))))
    if abs(extreme - HALF_CUBE) > EXTREME_TOLERANCE:
        raise ProgramRejected(f"largest |coordinate| is {extreme:.4f}, not {HALF_CUBE} (a cut removed an extreme?)")
    return ProgramCheck(tuple(volumes), extreme)
