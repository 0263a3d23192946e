"""Units of the design (one position code, the normalization cube) and the 2-D shapes its sketches are
made of: boxes, outlines with their holes, supports and sides, and the curves drawn on them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cadrecon.cad.constants import (
    ARGS_DIM,
    NORM_FACTOR,
)
from cadrecon.cad.curves import Arc, Circle, Curve, Line, cross2

TICK = 2.0 / ARGS_DIM  # one code of a position, size or extent: 1/128 in normalized units
# Extent codes decode to [-1, 1 - TICK]: a longer extent would be clipped at code 255.
MAX_EXTENT = 1.0 - TICK
HALF_CUBE = NORM_FACTOR  # DeepCAD normalization: the largest |bbox coordinate| is 0.75


def _choice(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = [name for name, w in weights.items() if w > 0]
    p = np.array([weights[name] for name in names], dtype=float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


@dataclass(frozen=True)
class Box:
    """An axis-aligned rectangle [u0, u1] x [v0, v1] in some 2-D frame."""

    u0: float
    v0: float
    u1: float
    v1: float

    @staticmethod
    def around(center: Sequence[float], width: float, height: float) -> Box:
        return Box(center[0] - width / 2, center[1] - height / 2, center[0] + width / 2, center[1] + height / 2)

    @property
    def width(self) -> float:
        return self.u1 - self.u0

    @property
    def height(self) -> float:
        return self.v1 - self.v0

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.u0 + self.u1) / 2, (self.v0 + self.v1) / 2])

    def shrunk(self, margin: float) -> Box | None:
        """The box moved in by ``margin`` on every side; None when nothing is left."""
        box = Box(self.u0 + margin, self.v0 + margin, self.u1 - margin, self.v1 - margin)
        return box if box.width > 0 and box.height > 0 else None

    def corners(self) -> np.ndarray:
        return np.array([[self.u0, self.v0], [self.u1, self.v0], [self.u1, self.v1], [self.u0, self.v1]])

    def mapped(self, matrix: np.ndarray, offset: np.ndarray = np.zeros(2)) -> Box:
        """The box of ``matrix @ corner + offset`` (exact for the signed permutations used here)."""
        points = self.corners() @ matrix.T + offset
        return Box(*points.min(axis=0), *points.max(axis=0))


def _line(a, b) -> Line:
    return Line(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


def _arc(start, end, center, ccw: bool) -> Arc:
    """The arc around ``center`` from ``start`` to ``end`` (counter-clockwise when ``ccw``), with
    DeepCAD's JSON angles: start_angle 0, end_angle = the sweep."""
    start, end, center = (np.asarray(p, dtype=float) for p in (start, end, center))
    a0 = math.atan2(*(start - center)[::-1])
    a1 = math.atan2(*(end - center)[::-1])
    sweep = (a1 - a0) % (2 * math.pi) if ccw else (a0 - a1) % (2 * math.pi)
    radius = float(np.linalg.norm(start - center))
    mid_angle = a0 + sweep / 2 if ccw else a0 - sweep / 2
    mid = center + radius * np.array([math.cos(mid_angle), math.sin(mid_angle)])
    return Arc(start, end, mid, center, radius, 0.0, sweep)


def _circle(center, radius: float) -> Circle:
    return Circle(np.asarray(center, dtype=float), float(radius))


def _rounded_polygon(vertices: Sequence[Sequence[float]], radii: Sequence[float]) -> list[Curve]:
    """A closed polygon (vertices counter-clockwise) whose corner i is rounded by an arc of
    radius ``radii[i]`` (0: sharp), tangent to both edges. The caller keeps the tangent lengths
    of two corners within their edge."""
    points = np.asarray(vertices, dtype=float)
    n = len(points)
    entries, exits, arcs = [], [], []
    for i in range(n):
        corner, radius = points[i], radii[i]
        if radius <= 0:
            entries.append(corner)
            exits.append(corner)
            arcs.append(None)
            continue
        d_in = corner - points[i - 1]
        d_out = points[(i + 1) % n] - corner
        d_in, d_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
        turn = math.atan2(cross2(d_in, d_out), float(np.dot(d_in, d_out)))  # > 0: a convex corner
        tangent = radius * math.tan(abs(turn) / 2)
        entry, exit_ = corner - d_in * tangent, corner + d_out * tangent
        center = entry + np.array([-d_in[1], d_in[0]]) * radius * math.copysign(1.0, turn)
        entries.append(entry)
        exits.append(exit_)
        arcs.append(_arc(entry, exit_, center, ccw=turn > 0))
    curves: list[Curve] = []
    for i in range(n):
        if arcs[i] is not None:
            curves.append(arcs[i])
        following = entries[(i + 1) % n]
        if not np.allclose(exits[i], following, rtol=0, atol=1e-12):
            curves.append(_line(exits[i], following))
    return curves


@dataclass(frozen=True)
class Side:
    """A straight outer edge of an outline, parallel to an axis: the edge lies at coordinate
    ``level`` of axis ``axis`` (0: u, 1: v), faces ``sign`` and spans [lo, hi] along the other
    axis; ``depth`` is the least material behind it."""

    axis: int
    sign: int
    level: float
    lo: float
    hi: float
    depth: float


@dataclass
class Shape2D:
    """A closed sketch region: ``loops[0]`` bounds it, the others are holes inside it.

    ``supports`` are hole-free rectangles inside the region (where a feature on the extruded
    cap can stand), ``sides`` its straight edges on the outline box (where a side feature can).
    """

    loops: list[list[Curve]]
    outline: Box
    supports: list[Box]
    sides: list[Side]

    @property
    def n_rows(self) -> int:
        return sum(1 + len(loop) for loop in self.loops)


def _box_sides(box: Box, spans: dict[tuple[int, int], tuple[float, float]], depth: tuple[float, float]) -> list[Side]:
    """Sides on the outline box: ``spans[(axis, sign)]`` = (lo, hi); depth[axis] behind them."""
    levels = {(0, -1): box.u0, (0, 1): box.u1, (1, -1): box.v0, (1, 1): box.v1}
    return [Side(axis, sign, levels[(axis, sign)], lo, hi, depth[axis]) for (axis, sign), (lo, hi) in spans.items()
            if hi > lo]


def _is_rectangle(loop: list[Curve]) -> bool:
    """Four axis-parallel lines: a face whose edges a notch can cross."""
    return len(loop) == 4 and all(isinstance(c, Line) and np.any(np.isclose(c.start, c.end)) for c in loop)


def _inside(box: Box, outer: Box) -> bool:
    return box.u0 >= outer.u0 and box.v0 >= outer.v0 and box.u1 <= outer.u1 and box.v1 <= outer.v1


def _map_curve(curve: Curve, matrix: np.ndarray) -> Curve:
    if isinstance(curve, Line):
        return Line(matrix @ curve.start, matrix @ curve.end)
    if isinstance(curve, Circle):
        return Circle(matrix @ curve.center, curve.radius)
    return Arc(matrix @ curve.start, matrix @ curve.end, matrix @ curve.mid, matrix @ curve.center, curve.radius,
               curve.start_angle, curve.end_angle)


def _map_shape(shape: Shape2D, matrix: np.ndarray) -> Shape2D:
    """A shape drawn in a face's coordinates, in sketch coordinates (``matrix``: a signed permutation)."""
    return Shape2D([[_map_curve(c, matrix) for c in loop] for loop in shape.loops], shape.outline.mapped(matrix),
                   [s.mapped(matrix) for s in shape.supports], [])


def _loop_box(loop: list[Curve]) -> Box:
    corners = np.concatenate([curve.bbox for curve in loop], axis=0)
    return Box(*corners.min(axis=0), *corners.max(axis=0))
