"""Executable geometry: what the kernel builds, independent of how a program was encoded.

Both DeepCAD paths end here: a quantized vector (``vec2CADsolid``) and an unquantized
sequence read from JSON (``json2pc``). Their differences (the JSON keeps its own ``y_axis``,
the vector path recomputes ``y = normal x x_axis``; canvas -> local scaling) are resolved by
the representation before this point, so the kernel has a single build path.

Coordinates of curves are 2-D, in model units, in the sketch plane's local frame whose origin
is the plane origin; a local point (u, v) is ``origin + u * x_axis + v * y_axis`` in 3-D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LineGeom:
    start: np.ndarray  # (2,)
    end: np.ndarray  # (2,)


@dataclass(frozen=True)
class ArcGeom:
    """A circular arc through three points, built like ``GC_MakeArcOfCircle(start, mid, end)``."""

    start: np.ndarray  # (2,)
    mid: np.ndarray  # (2,)
    end: np.ndarray  # (2,)


@dataclass(frozen=True)
class CircleGeom:
    center: np.ndarray  # (2,)
    radius: float


CurveGeom = LineGeom | ArcGeom | CircleGeom


@dataclass(frozen=True)
class PlaneGeom:
    origin: np.ndarray  # (3,)
    x_axis: np.ndarray  # (3,) unit
    y_axis: np.ndarray  # (3,) unit
    normal: np.ndarray  # (3,) unit, the extrusion direction

    def to_3d(self, uv: np.ndarray) -> np.ndarray:
        """Local (..., 2) -> world (..., 3)."""
        uv = np.asarray(uv, dtype=float)
        return self.origin + uv[..., :1] * self.x_axis + uv[..., 1:2] * self.y_axis


@dataclass(frozen=True)
class ExtrudeGeom:
    """One sketch-extrude: the first loop is the outer boundary, every other loop a hole."""

    plane: PlaneGeom
    loops: list[list[CurveGeom]]
    extent_one: float  # along +normal
    extent_two: float  # along -normal, used by TwoSides only
    operation: int  # constants.NEW_BODY / JOIN / CUT / INTERSECT
    extent_type: int  # constants.ONE_SIDE / SYMMETRIC / TWO_SIDES


ProgramGeom = list[ExtrudeGeom]
