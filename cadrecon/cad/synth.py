"""Seeded synthetic sketch-and-extrude programs shaped like DeepCAD's data, each checked to build.

One program is drawn, encoded and checked like this::

    design      a base body (a profile with holes, extruded one-sided, symmetric or two-sided)
                and features placed on its faces: bosses (join / new body), through holes, hole
                patterns, pockets, notches (cut), extensions on the base plane (join), trims
                (intersect); in continuous coordinates, as sketch planes, profiles and extents
    encode      Extrude objects -> CADSequence.normalized().quantized().to_vector(), the
                representation's own json2vec path (canonical curve and loop order included)
    check       decode the vector, require it to re-encode to itself, build it step by step with
                the kernel: every extrusion valid, one solid after every boolean, each extrusion
                changing the volume the way its boolean should (a join adds, a cut or an
                intersect removes), the final solid BRepCheck-valid and filling DeepCAD's
                normalized frame (``check_program``)

A draw that fails its check is redrawn from the next attempt's seed, so a program depends on
(seed, index) alone: ``np.random.default_rng([seed, index, attempt])``, whatever the number of
workers.

Coordinates. The design works in the frame the kernel will use: a sketch plane is chosen as a
JSON-style frame (normal, x axis), encoded to DeepCAD's angle codes and decoded back, so DeepCAD's
quirks are part of the design, not a surprise at build time (a normal with x < 0 comes back
turned by arctan, a normal of -z or a gamma of pi is clipped to code 255 and tilted by 1.4
degrees). Lengths are in normalized units, where one position code is ``TICK`` = 1/128. When the
base frame decodes to world axes ("exact"), the design is made so that normalization is the
identity (the largest |coordinate| is exactly 0.75) and every plane level and extent is a whole
number of ticks: a sketch on a face then lies exactly on that face after quantization. In-plane
positions go through the 256-level sketch canvas and move by up to a tick, so features keep a
clearance of a few ticks from edges and from each other, and a sketch plane that cannot be exact
(a side face, a rotated base frame) is offset by a slack: a join starts inside the body, a cut
outside it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from cadrecon.cad.constants import (ARGS_DIM, CUT, INTERSECT, JOIN, MAX_N_CURVES, MAX_N_EXT, MAX_N_LOOPS,
                                    MAX_TOTAL_LEN, NEW_BODY, NORM_FACTOR, ONE_SIDE, SYMMETRIC, TWO_SIDES)
from cadrecon.cad.curves import Arc, Circle, Curve, Line, cross2
from cadrecon.cad.errors import CadError
from cadrecon.cad.extrude import Extrude
from cadrecon.cad.plane import CoordSystem
from cadrecon.cad.sequence import CADSequence
from cadrecon.cad.sketch import Loop, Profile

TICK = 2.0 / ARGS_DIM  # one code of a position, size or extent: 1/128 in normalized units
# Extent codes decode to [-1, 1 - TICK]: a longer extent would be clipped at code 255.
MAX_EXTENT = 1.0 - TICK
HALF_CUBE = NORM_FACTOR  # DeepCAD normalization: the largest |bbox coordinate| is 0.75

BOOLEAN_CODES = {"new_body": NEW_BODY, "join": JOIN, "cut": CUT, "intersect": INTERSECT}
EXTENT_CODES = {"one_side": ONE_SIDE, "symmetric": SYMMETRIC, "two_sides": TWO_SIDES}

# JSON-style sketch frames (normal, x axis) of the axis-aligned planes, named as Onshape's
# standard planes and their opposites. "left" (normal -x) is decoded by DeepCAD's arctan as +x
# with the x axis flipped; "bottom" (normal -z) has theta = pi, clipped to code 255: its plane
# comes back tilted by 1.4 degrees and the design treats it like a rotated one.
AXIS_FRAMES: Dict[str, Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = {
    "top": ((0, 0, 1), (1, 0, 0)),
    "front": ((0, -1, 0), (1, 0, 0)),
    "right": ((1, 0, 0), (0, 1, 0)),
    "left": ((-1, 0, 0), (0, 1, 0)),
    "back": ((0, 1, 0), (-1, 0, 0)),
    "bottom": ((0, 0, -1), (1, 0, 0)),
}
PLANE_CHOICES = tuple(AXIS_FRAMES) + ("rotated",)


class ProgramRejected(CadError):
    """A drawn program that failed its check (or could not be designed); it is redrawn."""

    status = "rejected"


# ------------------------------------------------------------------------------ config
def _weights(**weights: float) -> Callable[[], Dict[str, float]]:
    return lambda: dict(weights)


@dataclass(frozen=True)
class SynthConfig:
    """The distribution of synthetic programs. Ranges are inclusive; weights need not sum to 1.

    Args:
        n_extrusions: sketch-extrude steps per program (the base body is the first); the count
            drawn is a target, a program ends earlier when no further feature fits.
        holes: inner loops of the base profile (each loop beyond the first is a hole).
        max_curves_per_loop: outlines with more curves are not drawn (DeepCAD allows 14).
        outer_shapes: weights of the base outlines (see ``OUTLINES``).
        feature_shapes: weights of the outlines of holes, bosses, pockets and cut tools.
        fillet_prob: chance that the convex corners of a polygonal outline are rounded by arcs.
        booleans: weights of the operation of every step after the first (``BOOLEAN_CODES``).
        extents: weights of the extent type of every step (``EXTENT_CODES``); a feature whose
            geometry cannot use the type drawn uses a one-sided extent.
        planes: weights of the base sketch plane (``PLANE_CHOICES``); "rotated" is a uniformly
            random frame (half of its normals have x < 0). Features lie on planes parallel or,
            for axis-aligned bases, perpendicular to it.
        aspect: footprint minor side / major side.
        thickness: base height / footprint major side, drawn log-uniformly (plates are common;
            above 1 the height dominates).
        feature_scale: a feature's size / the size of the face region it is placed on.
        snap: design lengths are multiples of ``snap`` position codes (1/128 each), so sizes
            repeat across programs like a designer's round numbers.
        clearance: position codes kept between loops, from edges and as the overlap of a join
            (quantization moves in-plane positions by up to about one code).
        max_attempts: draws per program before giving up.
    """

    n_extrusions: Tuple[int, int] = (1, 6)
    holes: Tuple[int, int] = (0, 4)
    max_curves_per_loop: int = 12
    outer_shapes: Dict[str, float] = field(default_factory=_weights(
        rectangle=0.24, circle=0.16, rounded_rectangle=0.08, slot=0.06, polygon=0.06, l_shape=0.09, t_shape=0.04,
        u_shape=0.05, plus=0.02, chamfered_rectangle=0.04, arch=0.05, gable=0.04, trapezoid=0.04, half_disc=0.03))
    feature_shapes: Dict[str, float] = field(default_factory=_weights(
        circle=0.5, rectangle=0.18, rounded_rectangle=0.1, slot=0.1, polygon=0.08, chamfered_rectangle=0.04))
    fillet_prob: float = 0.25
    booleans: Dict[str, float] = field(default_factory=_weights(join=0.42, cut=0.4, intersect=0.08, new_body=0.1))
    extents: Dict[str, float] = field(default_factory=_weights(one_side=0.8, symmetric=0.13, two_sides=0.07))
    planes: Dict[str, float] = field(default_factory=_weights(
        top=0.38, front=0.18, right=0.12, left=0.07, back=0.05, bottom=0.05, rotated=0.15))
    aspect: Tuple[float, float] = (0.3, 1.0)
    thickness: Tuple[float, float] = (0.06, 1.4)
    feature_scale: Tuple[float, float] = (0.3, 0.8)
    snap: int = 4
    clearance: int = 4
    max_attempts: int = 40

    def __post_init__(self) -> None:
        def check_range(name: str, low: float, high: float) -> None:
            a, b = getattr(self, name)
            if not low <= a <= b <= high:
                raise ValueError(f"SynthConfig.{name} = {(a, b)}: need {low} <= min <= max <= {high}")

        check_range("n_extrusions", 1, MAX_N_EXT)
        check_range("holes", 0, MAX_N_LOOPS - 1)
        check_range("aspect", 0.05, 1.0)
        check_range("thickness", 0.01, 4.0)
        check_range("feature_scale", 0.05, 1.0)
        if not 4 <= self.max_curves_per_loop <= MAX_N_CURVES - 1:
            raise ValueError(f"SynthConfig.max_curves_per_loop = {self.max_curves_per_loop}: need 4..{MAX_N_CURVES - 1}")
        for name, known in (("outer_shapes", OUTLINES), ("feature_shapes", OUTLINES), ("booleans", BOOLEAN_CODES),
                            ("extents", EXTENT_CODES), ("planes", PLANE_CHOICES)):
            weights = getattr(self, name)
            unknown = sorted(set(weights) - set(known))
            if unknown or any(w < 0 for w in weights.values()) or not sum(weights.values()) > 0:
                raise ValueError(f"SynthConfig.{name} = {weights}: weights must be >= 0, not all 0, with names "
                                 f"from {sorted(known)}" + (f" (unknown: {unknown})" if unknown else ""))
        if not 0 <= self.fillet_prob <= 1:
            raise ValueError(f"SynthConfig.fillet_prob = {self.fillet_prob}: need a probability")
        if self.snap < 1 or self.clearance < 2 or self.max_attempts < 1:
            raise ValueError("SynthConfig: snap >= 1, clearance >= 2 and max_attempts >= 1 are required")

    @staticmethod
    def preset(name: str) -> "SynthConfig":
        """A named configuration (``PRESETS``)."""
        if name not in PRESETS:
            raise ValueError(f"unknown synth preset {name!r}; known: {', '.join(PRESETS)}")
        return PRESETS[name]

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------ 2-D geometry
def _choice(rng: np.random.Generator, weights: Dict[str, float]) -> str:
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
    def around(center: Sequence[float], width: float, height: float) -> "Box":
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

    def shrunk(self, margin: float) -> Optional["Box"]:
        """The box moved in by ``margin`` on every side; None when nothing is left."""
        box = Box(self.u0 + margin, self.v0 + margin, self.u1 - margin, self.v1 - margin)
        return box if box.width > 0 and box.height > 0 else None

    def corners(self) -> np.ndarray:
        return np.array([[self.u0, self.v0], [self.u1, self.v0], [self.u1, self.v1], [self.u0, self.v1]])

    def mapped(self, matrix: np.ndarray, offset: np.ndarray = np.zeros(2)) -> "Box":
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


def _rounded_polygon(vertices: Sequence[Sequence[float]], radii: Sequence[float]) -> List[Curve]:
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
    curves: List[Curve] = []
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

    loops: List[List[Curve]]
    outline: Box
    supports: List[Box]
    sides: List[Side]

    @property
    def n_rows(self) -> int:
        return sum(1 + len(loop) for loop in self.loops)


def _box_sides(box: Box, spans: Dict[Tuple[int, int], Tuple[float, float]], depth: Tuple[float, float]) -> List[Side]:
    """Sides on the outline box: ``spans[(axis, sign)]`` = (lo, hi); depth[axis] behind them."""
    levels = {(0, -1): box.u0, (0, 1): box.u1, (1, -1): box.v0, (1, 1): box.v1}
    return [Side(axis, sign, levels[(axis, sign)], lo, hi, depth[axis]) for (axis, sign), (lo, hi) in spans.items()
            if hi > lo]


class _Outlines:
    """Outline families: each fills a box (touching all four of its sides, except polygon and
    circle in a non-square box) and returns a Shape2D without holes, or None if the box does not
    suit it. ``fillet`` is the radius of the rounded convex corners (0: sharp)."""

    @staticmethod
    def rectangle(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        r = min(fillet, min(box.width, box.height) / 2 - TICK) if fillet > 0 else 0.0
        loop = _rounded_polygon(box.corners(), [r] * 4)
        spans = {(1, -1): (box.u0 + r, box.u1 - r), (1, 1): (box.u0 + r, box.u1 - r),
                 (0, -1): (box.v0 + r, box.v1 - r), (0, 1): (box.v0 + r, box.v1 - r)}
        support = box.shrunk(r) if r > 0 else box
        return Shape2D([loop], box, [support], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def rounded_rectangle(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        radius = max(fillet, min(box.width, box.height) * float(rng.choice([0.15, 0.25, 0.35])))
        return _Outlines.rectangle(box, radius, rng)

    @staticmethod
    def chamfered_rectangle(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        c = min(box.width, box.height) * float(rng.choice([0.15, 0.25]))
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        loop = _rounded_polygon([(u0 + c, v0), (u1 - c, v0), (u1, v0 + c), (u1, v1 - c), (u1 - c, v1), (u0 + c, v1),
                                 (u0, v1 - c), (u0, v0 + c)], [0] * 8)
        spans = {(1, -1): (u0 + c, u1 - c), (1, 1): (u0 + c, u1 - c), (0, -1): (v0 + c, v1 - c), (0, 1): (v0 + c, v1 - c)}
        return Shape2D([loop], box, [box.shrunk(c / 2)], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def slot(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        """Two straight sides joined by half circles (an obround), along the box's long side."""
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        if box.width >= box.height:
            r = box.height / 2
            if box.width - 2 * r < 2 * TICK:
                return None
            a, b = u0 + r, u1 - r
            loop = [_line((a, v0), (b, v0)), _arc((b, v0), (b, v1), (b, v0 + r), True),
                    _line((b, v1), (a, v1)), _arc((a, v1), (a, v0), (a, v0 + r), True)]
            return Shape2D([loop], box, [Box(a, v0, b, v1)],
                           _box_sides(box, {(1, -1): (a, b), (1, 1): (a, b)}, (box.width, box.height)))
        r = box.width / 2
        if box.height - 2 * r < 2 * TICK:
            return None
        a, b = v0 + r, v1 - r
        loop = [_line((u1, a), (u1, b)), _arc((u1, b), (u0, b), (u0 + r, b), True),
                _line((u0, b), (u0, a)), _arc((u0, a), (u1, a), (u0 + r, a), True)]
        return Shape2D([loop], box, [Box(u0, a, u1, b)],
                       _box_sides(box, {(0, -1): (a, b), (0, 1): (a, b)}, (box.width, box.height)))

    @staticmethod
    def circle(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        r = min(box.width, box.height) / 2
        center = box.center
        half = r / math.sqrt(2)
        return Shape2D([[_circle(center, r)]], Box.around(center, 2 * r, 2 * r), [Box.around(center, 2 * half, 2 * half)],
                       [])

    @staticmethod
    def polygon(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        """A regular polygon (3, 5, 6 or 8 sides) in the box's incircle; even ones have a vertex on
        +u, odd ones on +v, so the polygon reaches the box there."""
        n = int(rng.choice([3, 5, 6, 8], p=[0.2, 0.2, 0.45, 0.15]))
        r = min(box.width, box.height) / 2
        center = box.center
        start = 0.0 if n % 2 == 0 else math.pi / 2
        vertices = [center + r * np.array([math.cos(start + 2 * math.pi * k / n), math.sin(start + 2 * math.pi * k / n)])
                    for k in range(n)]
        side = 2 * r * math.sin(math.pi / n)
        radius = min(fillet, side / (2 * math.tan(math.pi / n)) * 0.45) if fillet > 0 else 0.0
        loop = _rounded_polygon(vertices, [radius] * n)
        half = r * math.cos(math.pi / n) / math.sqrt(2) - radius
        points = np.array(vertices)
        outline = Box(*points.min(axis=0), *points.max(axis=0))
        return Shape2D([loop], outline, [Box.around(center, 2 * half, 2 * half)] if half > 0 else [], [])

    @staticmethod
    def _rectilinear(box: Box, vertices: List[Tuple[float, float]], arms: List[Box], fillet: float,
                     rng: np.random.Generator) -> Optional[Shape2D]:
        """A polygon of axis-parallel edges, mirrored at random, with convex corners rounded."""
        flip_u, flip_v = bool(rng.integers(2)), bool(rng.integers(2))

        def mirror(u: float, v: float) -> Tuple[float, float]:
            return (box.u0 + box.u1 - u if flip_u else u, box.v0 + box.v1 - v if flip_v else v)

        points = [mirror(*p) for p in vertices]
        if flip_u != flip_v:  # one mirror turns the polygon clockwise
            points = points[::-1]
        arms = [Box(*np.minimum(mirror(a.u0, a.v0), mirror(a.u1, a.v1)), *np.maximum(mirror(a.u0, a.v0),
                                                                                     mirror(a.u1, a.v1)))
                for a in arms]
        array = np.array(points)
        n = len(points)
        shortest = min(float(np.linalg.norm(array[(i + 1) % n] - array[i])) for i in range(n))
        radius = min(fillet, shortest / 2 - TICK) if fillet > 0 else 0.0
        radii = []
        for i in range(n):
            turn = cross2(array[i] - array[i - 1], array[(i + 1) % n] - array[i])
            radii.append(radius if turn > 0 else 0.0)
        loop = _rounded_polygon(points, radii)
        # Sides: the straight part of each edge on the outline box (the longest one per side);
        # behind any of them lies at least the thinnest arm.
        levels = {(0, -1): box.u0, (0, 1): box.u1, (1, -1): box.v0, (1, 1): box.v1}
        spans: Dict[Tuple[int, int], Tuple[float, float]] = {}
        for i in range(n):
            a, b = array[i], array[(i + 1) % n]
            axis = 0 if a[0] == b[0] else 1  # the edge lies at u = const (axis 0) or v = const
            direction = (b - a) / np.linalg.norm(b - a)
            p, q = a + direction * radii[i], b - direction * radii[(i + 1) % n]
            lo, hi = sorted((p[1 - axis], q[1 - axis]))
            for key in ((axis, -1), (axis, 1)):
                longest = spans.get(key)
                if a[axis] == levels[key] and (longest is None or hi - lo > longest[1] - longest[0]):
                    spans[key] = (lo, hi)
        depth = (min(arm.width for arm in arms), min(arm.height for arm in arms))
        supports = [s for s in (arm.shrunk(radius) if radius > 0 else arm for arm in arms) if s is not None]
        return Shape2D([loop], box, supports, _box_sides(box, spans, depth))

    @staticmethod
    def _arm(box: Box, rng: np.random.Generator) -> Tuple[float, float]:
        ratios = np.array([0.3, 0.4, 0.5])
        return float(rng.choice(ratios)) * box.width, float(rng.choice(ratios)) * box.height

    @staticmethod
    def l_shape(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = _Outlines._arm(box, rng)
        vertices = [(u0, v0), (u1, v0), (u1, v0 + a), (u0 + b, v0 + a), (u0 + b, v1), (u0, v1)]
        arms = [Box(u0, v0, u1, v0 + a), Box(u0, v0 + a, u0 + b, v1)]
        return _Outlines._rectilinear(box, vertices, arms, fillet, rng)

    @staticmethod
    def t_shape(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = _Outlines._arm(box, rng)
        uc = (u0 + u1) / 2
        vertices = [(uc - b / 2, v0), (uc + b / 2, v0), (uc + b / 2, v1 - a), (u1, v1 - a), (u1, v1), (u0, v1),
                    (u0, v1 - a), (uc - b / 2, v1 - a)]
        arms = [Box(u0, v1 - a, u1, v1), Box(uc - b / 2, v0, uc + b / 2, v1 - a)]
        return _Outlines._rectilinear(box, vertices, arms, fillet, rng)

    @staticmethod
    def u_shape(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = _Outlines._arm(box, rng)
        b = min(b, box.width * 0.35)
        vertices = [(u0, v0), (u1, v0), (u1, v1), (u1 - b, v1), (u1 - b, v0 + a), (u0 + b, v0 + a), (u0 + b, v1),
                    (u0, v1)]
        arms = [Box(u0, v0, u1, v0 + a), Box(u0, v0 + a, u0 + b, v1), Box(u1 - b, v0 + a, u1, v1)]
        return _Outlines._rectilinear(box, vertices, arms, fillet, rng)

    @staticmethod
    def plus(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = _Outlines._arm(box, rng)
        uc, vc = box.center
        vertices = [(uc - b / 2, v0), (uc + b / 2, v0), (uc + b / 2, vc - a / 2), (u1, vc - a / 2), (u1, vc + a / 2),
                    (uc + b / 2, vc + a / 2), (uc + b / 2, v1), (uc - b / 2, v1), (uc - b / 2, vc + a / 2),
                    (u0, vc + a / 2), (u0, vc - a / 2), (uc - b / 2, vc - a / 2)]
        arms = [Box(u0, vc - a / 2, u1, vc + a / 2), Box(uc - b / 2, v0, uc + b / 2, vc - a / 2),
                Box(uc - b / 2, vc + a / 2, uc + b / 2, v1)]
        return _Outlines._rectilinear(box, vertices, arms, 0.0, rng)

    @staticmethod
    def arch(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        """A rectangle ending in a half circle on its +v side (a tombstone)."""
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        r = box.width / 2
        if box.height < r + 4 * TICK:
            return None
        uc = (u0 + u1) / 2
        loop = [_line((u0, v0), (u1, v0)), _line((u1, v0), (u1, v1 - r)), _arc((u1, v1 - r), (u0, v1 - r), (uc, v1 - r), True),
                _line((u0, v1 - r), (u0, v0))]
        spans = {(1, -1): (u0, u1), (0, -1): (v0, v1 - r), (0, 1): (v0, v1 - r)}
        return Shape2D([loop], box, [Box(u0, v0, u1, v1 - r)], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def gable(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        """A rectangle with a triangular roof on its +v side."""
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        eave = v1 - box.height * float(rng.choice([0.3, 0.45]))
        loop = _rounded_polygon([(u0, v0), (u1, v0), (u1, eave), ((u0 + u1) / 2, v1), (u0, eave)], [0] * 5)
        spans = {(1, -1): (u0, u1), (0, -1): (v0, eave), (0, 1): (v0, eave)}
        return Shape2D([loop], box, [Box(u0, v0, u1, eave)], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def trapezoid(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        inset = box.width * float(rng.choice([0.15, 0.25]))
        loop = _rounded_polygon([(u0, v0), (u1, v0), (u1 - inset, v1), (u0 + inset, v1)], [0] * 4)
        return Shape2D([loop], box, [Box(u0 + inset, v0, u1 - inset, v1)],
                       _box_sides(box, {(1, -1): (u0, u1)}, (box.width, box.height)))

    @staticmethod
    def half_disc(box: Box, fillet: float, rng: np.random.Generator) -> Optional[Shape2D]:
        """A half circle standing on its diameter (the box's -v side)."""
        r = min(box.width / 2, box.height)
        uc = (box.u0 + box.u1) / 2
        loop = [_line((uc - r, box.v0), (uc + r, box.v0)), _arc((uc + r, box.v0), (uc - r, box.v0), (uc, box.v0), True)]
        outline = Box(uc - r, box.v0, uc + r, box.v0 + r)
        half = r / math.sqrt(2)
        return Shape2D([loop], outline, [Box(uc - half, box.v0, uc + half, box.v0 + half)],
                       _box_sides(outline, {(1, -1): (uc - r, uc + r)}, (outline.width, outline.height)))


OUTLINES: Dict[str, Callable[[Box, float, np.random.Generator], Optional[Shape2D]]] = {
    name: getattr(_Outlines, name) for name in (
        "rectangle", "rounded_rectangle", "chamfered_rectangle", "slot", "circle", "polygon", "l_shape", "t_shape",
        "u_shape", "plus", "arch", "gable", "trapezoid", "half_disc")}

PRESETS: Dict[str, SynthConfig] = {
    # Rich: up to 6 steps, up to 4 holes, every outline, rotated planes.
    "default": SynthConfig(),
    # What a toy model trained on one CPU for minutes can learn to see at 112 px: one or two
    # steps (a base body and one join or cut), up to two holes, outlines whose curve counts differ
    # visibly, the three standard planes (a rotated plane's 8-bit angles are the hardest
    # parameters), sizes on a 1/16 grid.
    "quickstart": SynthConfig(
        n_extrusions=(1, 2), holes=(0, 2), max_curves_per_loop=8,
        outer_shapes=_weights(rectangle=0.4, circle=0.3, rounded_rectangle=0.1, slot=0.1, l_shape=0.1)(),
        feature_shapes=_weights(circle=0.65, rectangle=0.35)(),
        fillet_prob=0.1,
        booleans=_weights(join=0.5, cut=0.5)(),
        extents=_weights(one_side=0.9, symmetric=0.1)(),
        planes=_weights(top=0.6, front=0.2, right=0.2)(),
        thickness=(0.1, 1.0), snap=8),
}


# ---------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class Frame:
    """A sketch plane's orientation: the JSON-style axes it is encoded from and the axes the
    kernel builds with (decoded from its 8-bit codes). ``exact``: the decoded axes are world
    axes, so plane levels along the normal survive quantization unchanged."""

    normal_in: Tuple[float, float, float]
    x_in: Tuple[float, float, float]
    normal: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray
    exact: bool

    @staticmethod
    def encode(normal_in: Sequence[float], x_in: Sequence[float]) -> "Frame":
        plane = CoordSystem.from_axes(np.asarray(normal_in, dtype=float), np.asarray(x_in, dtype=float))
        normal, x_axis, y_axis = plane.quantized().axes()
        axes = np.stack([normal, x_axis, y_axis])
        exact = bool(np.all(np.abs(np.abs(axes) - np.round(np.abs(axes))) < 1e-12))
        if exact:  # drop the 1e-17 noise of cos(pi / 2)
            normal, x_axis, y_axis = (np.round(a) + 0.0 for a in (normal, x_axis, y_axis))
        return Frame(tuple(float(c) for c in normal_in), tuple(float(c) for c in x_in), normal, x_axis, y_axis, exact)

    @property
    def plane(self) -> CoordSystem:
        return CoordSystem.from_axes(np.array(self.normal_in), np.array(self.x_in))

    def local_axes(self) -> np.ndarray:
        """(3, 3): rows x, y, normal."""
        return np.stack([self.x_axis, self.y_axis, self.normal])


def _random_frame(rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    x_axis = np.cross(normal, helper)
    x_axis /= np.linalg.norm(x_axis)
    angle = rng.uniform(0, 2 * math.pi)
    x_axis = x_axis * math.cos(angle) + np.cross(normal, x_axis) * math.sin(angle)
    return normal, x_axis


# ------------------------------------------------------------------------------ design
@dataclass
class _Step:
    """One sketch-extrude of the design. ``origin`` (base-frame local coordinates) is the point
    of the sketch plane where the profile's local (0, 0) is."""

    frame: Frame
    origin: np.ndarray  # (3,) in the base frame's local (u, v, w)
    shape: Shape2D
    operation: int
    extent_type: int
    extent_one: float
    extent_two: float
    feature: str

    @property
    def n_rows(self) -> int:
        return self.shape.n_rows + 1

    def interval(self) -> Tuple[float, float]:
        """The prism's span along the sketch normal."""
        if self.extent_type == SYMMETRIC:
            return -abs(self.extent_one), abs(self.extent_one)
        if self.extent_type == TWO_SIDES:
            ends = (0.0, self.extent_one, -self.extent_two)
            return min(ends), max(ends)
        return min(0.0, self.extent_one), max(0.0, self.extent_one)


@dataclass
class _Face:
    """A planar face of the design where a feature may be sketched.

    It is normal to local axis ``axis`` (0 u, 1 v, 2 w), faces ``sign`` and lies at ``level``;
    ``region`` is a hole-free rectangle of it in its in-plane axes (the other two, in order).
    ``depth``: material behind it everywhere over the region; ``through``: how far a cut must go
    to leave the body; ``exact``: a sketch on it lies exactly on it after quantization;
    ``group``: faces over the same material column (a through cut spoils them all); ``bounds``:
    the whole face when it is that rectangle (notches cut across its edges).
    """

    axis: int
    sign: int
    level: float
    region: Box
    depth: float
    through: float
    exact: bool
    group: int
    bounds: Optional[Box] = None


_IN_PLANE = {0: (1, 2), 1: (0, 2), 2: (0, 1)}


class _Designer:
    """Draws one design: the base body, then features until the target count is reached or no
    feature fits (see the module docstring)."""

    def __init__(self, rng: np.random.Generator, config: SynthConfig) -> None:
        self.rng = rng
        self.cfg = config
        self.steps: List[_Step] = []
        self.faces: List[_Face] = []
        self.base_sides: List[_Face] = []  # sides of the base outline (extensions attach there)
        self.rows = 1  # the final EOS
        self.lo = np.full(3, np.inf)  # local bounding box of the material added so far
        self.hi = np.full(3, -np.inf)
        self.next_group = 0
        self.target = 1  # extrusions to draw, set by draw()

    # ------------------------------------------------------------------ small helpers
    def snap(self, length: float, minimum: int = 1) -> float:
        """A length rounded to the design grid (``snap`` ticks), at least ``minimum`` grid steps."""
        step = self.cfg.snap * TICK
        return max(minimum, round(length / step)) * step

    @staticmethod
    def tick(value: float) -> float:
        return round(value / TICK) * TICK

    def uniform(self, bounds: Tuple[float, float]) -> float:
        return float(self.rng.uniform(*bounds))

    def extent_type(self) -> int:
        return EXTENT_CODES[_choice(self.rng, self.cfg.extents)]

    def group(self) -> int:
        self.next_group += 1
        return self.next_group

    @property
    def clear(self) -> float:
        """In-plane clearance; doubled for a rotated base, whose design is scaled by normalization."""
        return self.cfg.clearance * TICK * (1 if self.base.exact else 2)

    def slack(self, exact: bool) -> float:
        """Offset of a sketch plane that cannot sit exactly on its face."""
        return 0.0 if exact else self.clear

    def fits(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Material inside the normalization cube [-0.75, 0.75]^3 (local coordinates)."""
        return bool(np.all(lo >= -HALF_CUBE - 1e-12) and np.all(hi <= HALF_CUBE + 1e-12))

    def add(self, step: _Step) -> bool:
        """Append ``step`` if the vector stays within MAX_TOTAL_LEN; joins must stay in the cube."""
        if self.rows + step.n_rows > MAX_TOTAL_LEN or len(self.steps) >= MAX_N_EXT:
            return False
        if step.operation in (NEW_BODY, JOIN):
            lo, hi = self.local_box(step)
            lo, hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
            if not self.fits(lo, hi):
                return False
            self.lo, self.hi = lo, hi
        elif step.operation == INTERSECT:
            lo, hi = self.local_box(step)
            self.lo, self.hi = np.maximum(self.lo, lo), np.minimum(self.hi, hi)
        self.steps.append(step)
        self.rows += step.n_rows
        return True

    def local_box(self, step: _Step) -> Tuple[np.ndarray, np.ndarray]:
        """Bounding box of a step's prism in base-frame local coordinates. Sketch planes are parallel
        or (exact bases only) perpendicular to the base, so the map is a signed permutation."""
        outline = _loop_box(step.shape.loops[0])
        a, b = step.interval()
        rotation = step.frame.local_axes() @ self.base.local_axes().T  # rows: sketch axes in local coordinates
        corners = np.array([[u, v, t] for u in (outline.u0, outline.u1) for v in (outline.v0, outline.v1) for t in (a, b)])
        points = step.origin + corners @ rotation
        return points.min(axis=0), points.max(axis=0)

    # ----------------------------------------------------------------------- outlines
    def outline(self, weights: Dict[str, float], box: Box) -> Tuple[str, Shape2D]:
        """A base outline filling ``box``: (name, shape). An outline that does not suit the box, or
        has too many curves once its corners are rounded, is drawn again (then without fillets)."""
        for attempt in range(8):
            name = _choice(self.rng, weights)
            fillet = 0.0
            if attempt < 4 and self.rng.random() < self.cfg.fillet_prob:
                fillet = self.snap(min(box.width, box.height) * float(self.rng.choice([0.1, 0.2, 0.3])))
            shape = OUTLINES[name](box, fillet, self.rng)
            if shape is not None and len(shape.loops[0]) <= self.cfg.max_curves_per_loop:
                return name, shape
        raise ProgramRejected(f"no outline of {sorted(weights)} suits a {box.width:.3f} x {box.height:.3f} footprint")

    def feature_outline(self, region: Box, scale: Optional[float] = None,
                        center: Optional[np.ndarray] = None) -> Optional[Shape2D]:
        """A feature's outline inside ``region``: its size a fraction of the region, snapped; centred
        on ``center``, else on the region's centre or (40%) somewhere else inside it."""
        scale = self.uniform(self.cfg.feature_scale) if scale is None else scale
        name = _choice(self.rng, self.cfg.feature_shapes)
        if name in ("circle", "polygon"):
            side = self.snap(scale * min(region.width, region.height), minimum=2)
            width = height = side
        else:
            width = self.snap(scale * region.width, minimum=2)
            height = self.snap(scale * region.height * float(self.rng.choice([0.5, 0.75, 1.0])), minimum=2)
        width, height = min(width, region.width), min(height, region.height)
        if min(width, height) < 2 * self.cfg.snap * TICK:
            return None
        if center is None:
            free = np.array([region.width - width, region.height - height])
            offset = 0.0 if self.rng.random() < 0.6 else (self.rng.random(2) - 0.5) * free
            center = region.center + offset
        center = np.array([self.tick(c) for c in center])
        box = Box.around(center, width, height)
        box = Box(max(box.u0, region.u0), max(box.v0, region.v0), min(box.u1, region.u1), min(box.v1, region.v1))
        fillet = self.snap(min(width, height) * 0.2) if self.rng.random() < self.cfg.fillet_prob else 0.0
        shape = OUTLINES[name](box, fillet, self.rng)
        if shape is None or len(shape.loops[0]) > self.cfg.max_curves_per_loop:
            return None
        return shape

    # -------------------------------------------------------------------------- holes
    def add_holes(self, shape: Shape2D, name: str, count: int) -> Shape2D:
        """Up to ``count`` holes strictly inside ``shape``, none overlapping; returns the shape with
        holes and with supports reduced to hole-free rectangles."""
        if count == 0 or not shape.supports:
            return shape
        gap = 2 * self.clear
        supports = sorted(shape.supports, key=lambda s: -min(s.width, s.height))
        if len(supports) > 1:  # arms of L/T/U/plus outlines: one hole in the middle of each
            holes, kept = [], []
            for arm in supports:
                inner = arm.shrunk(gap)
                if len(holes) < count and inner is not None and min(inner.width, inner.height) >= 4 * TICK:
                    hole = self.feature_outline(inner, center=inner.center)
                    if hole is not None:
                        holes.append(hole.loops[0])
                        continue
                kept.append(arm)
            return Shape2D(shape.loops + holes, shape.outline, kept, shape.sides)
        inner = supports[0].shrunk(gap)
        if inner is None:
            return shape
        if name in ("circle", "polygon"):
            return self._ring_holes(shape, inner, count)
        return self._grid_holes(shape, inner, count)

    def _ring_holes(self, shape: Shape2D, inner: Box, count: int) -> Shape2D:
        """A central hole and/or a bolt circle, in the incircle of a round outline."""
        center = inner.center
        reach = min(inner.width, inner.height) / 2 * math.sqrt(2)  # the incircle, inner is its square
        loops = list(shape.loops)
        with_center = count == 1 or (count >= 3 and self.rng.random() < 0.5)
        ring = count - int(with_center)  # a bolt circle of 2 or more holes
        central_r = 0.0
        if with_center:
            scale = 0.3 if ring else self.uniform((0.3, 0.8))
            central_r = self.snap(reach * scale)
            if central_r >= reach - self.clear:
                return shape
            loops.append([_circle(center, central_r)])
        supports: List[Box] = []
        if ring >= 2:
            hole_r = self.snap(reach * self.uniform((0.08, 0.16)))
            radius = self.tick((central_r + self.clear + hole_r + reach) / 2)
            chord = 2 * radius * math.sin(math.pi / ring)
            if radius - hole_r < central_r + self.clear or radius + hole_r > reach or chord < 2 * hole_r + self.clear:
                return Shape2D(loops[:len(shape.loops) + int(with_center)], shape.outline, [], shape.sides)
            start = float(self.rng.choice([0.0, math.pi / ring, math.pi / 2]))
            for k in range(ring):
                angle = start + 2 * math.pi * k / ring
                loops.append([_circle(center + radius * np.array([math.cos(angle), math.sin(angle)]), hole_r)])
            if not with_center:
                half = (radius - hole_r - self.clear) / math.sqrt(2)
                if half > 2 * TICK:
                    supports.append(Box.around(center, 2 * half, 2 * half))
        elif not with_center:
            return shape
        return Shape2D(loops, shape.outline, supports, shape.sides)

    def _grid_holes(self, shape: Shape2D, inner: Box, count: int) -> Shape2D:
        """A central hole, a pair or a row along the long side, or corner holes (plus a centre)."""
        loops = list(shape.loops)
        long_u = inner.width >= inner.height
        center = inner.center
        if count == 1:
            hole = self.feature_outline(inner, center=center)
            return Shape2D(loops + [hole.loops[0]], shape.outline, [], shape.sides) if hole else shape
        short = min(inner.width, inner.height)
        corners = count >= 4 and inner.width > 0.3 * inner.height and inner.height > 0.3 * inner.width
        if corners:
            r = self.snap(short * self.uniform((0.08, 0.18)))
            if 4 * r + self.clear > short:
                return shape
            box = inner.shrunk(r)
            points = [np.array(p) for p in box.corners()]
            with_center = count == 5
            free = inner.shrunk(2 * r + self.clear)
            if with_center and free is not None:
                hole = self.feature_outline(free, center=center)
                if hole is not None:
                    loops.append(hole.loops[0])
                    free = None
            loops += [[_circle(p, r)] for p in points]
            return Shape2D(loops, shape.outline, [free] if free is not None else [], shape.sides)
        n = min(count, 4)
        r = self.snap(short / 2 * self.uniform((0.3, 0.6)))
        length = inner.width if long_u else inner.height
        pitch = (length - 2 * r) / (n - 1) if n > 1 else 0.0
        if r <= 0 or pitch < 2 * r + self.clear:
            return shape
        axis = np.array([1.0, 0.0]) if long_u else np.array([0.0, 1.0])
        first = center - axis * (length / 2 - r)
        for k in range(n):
            loops.append([_circle(np.array([self.tick(c) for c in first + axis * pitch * k]), r)])
        return Shape2D(loops, shape.outline, [], shape.sides)

    # ------------------------------------------------------------------------ the base
    def draw_base_frame(self) -> Frame:
        name = _choice(self.rng, self.cfg.planes)
        if name == "rotated":
            return Frame.encode(*_random_frame(self.rng))
        normal, x_axis = AXIS_FRAMES[name]
        in_plane = [np.array(a, dtype=float) for a in np.eye(3) if abs(np.dot(a, normal)) < 0.5]
        if self.rng.random() < 0.3:  # another in-plane x axis (gamma code) than the standard one
            x_axis = in_plane[int(self.rng.integers(2))] * float(self.rng.choice([-1.0, 1.0]))
        return Frame.encode(normal, x_axis)

    def draw_base(self) -> None:
        """The first extrusion: a footprint in the base plane, extruded so that the body reaches
        the normalization cube's boundary exactly on its dominant axis."""
        rng = self.rng
        self.base = self.draw_base_frame()
        aspect = self.uniform(self.cfg.aspect)
        height = math.exp(self.uniform(tuple(math.log(t) for t in self.cfg.thickness)))  # log-uniform: plates
        extent_type = self.extent_type()
        placements = ("centered", "corner", "centered_edge")
        placement = placements[int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
        # Relative footprint (major side 1) and the span it reaches from the origin.
        major, minor = 1.0, aspect
        reach_major = major / 2 if placement == "centered" else major
        reach_minor = minor if placement == "corner" else minor / 2
        if extent_type == ONE_SIDE:
            reach_w = height
        elif extent_type == SYMMETRIC:
            reach_w = height / 2
        else:
            split = float(rng.choice([0.5, 0.65, 0.8]))
            reach_w = height * split
        scale = HALF_CUBE / max(reach_major, reach_minor, reach_w)
        if reach_w * scale >= HALF_CUBE - 1e-9:  # the height dominates: it reaches the cube exactly
            w_reach = HALF_CUBE
            major_len = self.snap(scale * major)
            minor_len = self.snap(scale * minor)
        else:  # the footprint dominates: its major side reaches the cube exactly
            w_reach = self.snap(scale * reach_w, minimum=2)
            major_len = 2 * HALF_CUBE if placement == "centered" else HALF_CUBE
            minor_len = self.snap(scale * minor, minimum=4)
        minor_len = min(minor_len, major_len)
        if extent_type == ONE_SIDE:
            sign = -1.0 if rng.random() < 0.15 else 1.0
            e1, e2, w_lo, w_hi = sign * w_reach, 0.0, min(0.0, sign * w_reach), max(0.0, sign * w_reach)
        elif extent_type == SYMMETRIC:
            e1, e2, w_lo, w_hi = w_reach, 0.0, -w_reach, w_reach
        else:
            other = self.snap(w_reach * (1 - split) / split)
            e1, e2 = (w_reach, other) if rng.random() < 0.5 else (other, w_reach)
            w_lo, w_hi = -e2, e1
        # The footprint box, the major side along u or v.
        along_u = rng.random() < 0.6
        sizes = (major_len, minor_len) if along_u else (minor_len, major_len)
        lows = []
        for k, size in enumerate(sizes):
            is_major = (k == 0) == along_u
            if placement == "centered" or (placement == "centered_edge" and is_major):
                lows.append(-self.tick(size / 2) if not is_major else -size / 2)
            else:
                lows.append(0.0 if rng.random() < 0.75 else -size)
        box = Box(lows[0], lows[1], lows[0] + sizes[0], lows[1] + sizes[1])
        name, shape = self.outline(self.cfg.outer_shapes, box)
        holes = int(rng.integers(self.cfg.holes[0], self.cfg.holes[1] + 1))
        shape = self.add_holes(shape, name, holes)
        step = _Step(self.base, np.zeros(3), shape, NEW_BODY, extent_type, e1, e2, "base")
        if not self.add(step):
            raise ProgramRejected("the base body does not fit")
        thickness = w_hi - w_lo
        exact = self.base.exact
        bounds = shape.outline if _is_rectangle(shape.loops[0]) else None
        for support in shape.supports:
            group = self.group()
            for sign, level in ((1, w_hi), (-1, w_lo)):
                self.faces.append(_Face(2, sign, level, support, thickness, thickness, exact, group, bounds))
        if exact:  # side faces take perpendicular sketch planes, exact only on an exact base
            for side in shape.sides:
                through = shape.outline.width if side.axis == 0 else shape.outline.height
                face = _Face(side.axis, side.sign, side.level, Box(side.lo, w_lo, side.hi, w_hi), side.depth,
                             through, False, self.group())
                self.faces.append(face)
                self.base_sides.append(face)
        self.base_shape = shape
        self.base_name = name
        self.base_span = (w_lo, w_hi)
        self.base_box = (self.lo.copy(), self.hi.copy())

    # ----------------------------------------------------------------------- placement
    def placement(self, axis: int, level: float) -> Tuple[Frame, np.ndarray, np.ndarray]:
        """A sketch plane normal to local ``axis`` at ``level``: (frame, origin, map) where ``map``
        (2x2) takes the face's in-plane coordinates (``_IN_PLANE[axis]``) to sketch coordinates."""
        origin = np.zeros(3)
        origin[axis] = level
        if axis == 2:
            return self.base, origin, np.eye(2)
        local = self.base.local_axes()  # rows: world directions of local u, v, w
        a, b = _IN_PLANE[axis]
        # Either normal, any in-plane x axis, in random order; the first that decodes exactly (a
        # normal of -z or a gamma of pi is clipped to code 255 and tilted) is the plane.
        candidates = [(local[axis] * s, local[k] * t) for s in (-1.0, 1.0) for k in (a, b) for t in (-1.0, 1.0)]
        for i in self.rng.permutation(len(candidates)):
            frame = Frame.encode(*candidates[i])
            if frame.exact:
                break
        else:  # unreachable for an exact base: some x axis always gives an exact code
            raise ProgramRejected("no exact perpendicular sketch frame")
        face_axes = np.stack([local[a], local[b]])  # (2, 3) world directions of the face's in-plane axes
        matrix = np.round(np.stack([frame.x_axis, frame.y_axis]) @ face_axes.T)
        return frame, origin, matrix

    def along_normal(self, frame: Frame, axis: int, sign: int) -> float:
        """+1 when the frame's decoded normal points along ``sign`` times local ``axis``."""
        direction = self.base.local_axes()[axis] * sign
        return float(np.sign(np.dot(frame.normal, direction)))

    def extents(self, frame: Frame, axis: int, sign: int, outward: Tuple[float, float],
                extent_type: int) -> Optional[Tuple[int, float, float]]:
        """DeepCAD extents (type, e1, e2) of a prism spanning ``outward`` = (o0, o1) measured from
        the sketch plane along the face's outward direction; None when the type cannot express it."""
        o0, o1 = outward
        s = self.along_normal(frame, axis, sign)
        lo, hi = sorted((s * o0, s * o1))
        if max(-lo, hi) > MAX_EXTENT:
            return None
        if extent_type == SYMMETRIC and abs(lo + hi) < 1e-12:
            return SYMMETRIC, hi, 0.0
        if extent_type == TWO_SIDES and lo < 0 < hi:
            return TWO_SIDES, hi, -lo
        if abs(lo) < 1e-12:
            return ONE_SIDE, hi, 0.0
        if abs(hi) < 1e-12:
            return ONE_SIDE, lo, 0.0
        return None

    def cut_spec(self, depth: float, slack: float, extent_type: int) -> Optional[Tuple[int, float, Tuple[float, float]]]:
        """How to cut ``depth`` deep into a face: (extent type, plane offset outward of the face,
        span from the plane). One-sided cuts start ``slack`` outside the face; symmetric and
        two-sided ones are sketched on the face (their outer half cuts air). A cut longer than the
        extent codes allow is sketched on a plane inside the body and cut symmetrically."""
        if extent_type == SYMMETRIC:
            spec = (SYMMETRIC, 0.0, (-depth, depth))
        elif extent_type == TWO_SIDES:
            spec = (TWO_SIDES, 0.0, (-depth, self.clear))
        else:
            spec = (ONE_SIDE, slack, (-(depth + slack), 0.0))
        if max(abs(e) for e in spec[2]) <= MAX_EXTENT:
            return spec
        half = math.ceil((depth + slack) / 2 / TICK - 1e-9) * TICK
        return (SYMMETRIC, slack - half, (-half, half)) if half <= MAX_EXTENT else None

    def step_on(self, face: _Face, shape: Shape2D, operation: int, offset: float, outward: Tuple[float, float],
                extent_type: int, feature: str, frame_info=None) -> Optional[_Step]:
        """A step sketched on a plane ``offset`` outward of ``face`` (shape in sketch coordinates)."""
        frame, origin, _ = frame_info or self.placement(face.axis, face.level)
        origin = origin.copy()
        origin[face.axis] = face.level + face.sign * offset
        extents = self.extents(frame, face.axis, face.sign, outward, extent_type)
        if extents is None:
            return None
        return _Step(frame, origin, shape, operation, extents[0], extents[1], extents[2], feature)

    def region_on(self, face: _Face) -> Tuple[Tuple[Frame, np.ndarray, np.ndarray], Optional[Box]]:
        info = self.placement(face.axis, face.level)
        region = face.region.shrunk(self.clear)
        return info, (region.mapped(info[2]) if region is not None else None)

    # ------------------------------------------------------------------------- features
    def boss(self, face: _Face, operation: int) -> bool:
        """A join standing on ``face``: a feature outline (sometimes a tube) extruded outward."""
        info, region = self.region_on(face)
        if region is None:
            return False
        shape = self.feature_outline(region)
        if shape is None:
            return False
        if self.rng.random() < 0.25 and self.cfg.holes[1] > 0 and shape.supports:
            inner = shape.supports[0].shrunk(self.clear)
            if inner is not None and min(inner.width, inner.height) > 4 * TICK:
                hole = self.feature_outline(inner, scale=self.uniform((0.4, 0.8)), center=inner.center)
                if hole is not None:
                    shape = Shape2D(shape.loops + [hole.loops[0]], shape.outline, [], shape.sides)
        room = HALF_CUBE - face.sign * face.level
        size = max(shape.outline.width, shape.outline.height)
        height = self.snap(size * self.uniform((0.25, 1.5)), minimum=2)
        height = min(height, self.snap(room, minimum=0) if room > 0 else 0.0)
        if height < 2 * self.cfg.snap * TICK:
            return False
        slack = self.slack(face.exact)
        extent_type = self.extent_type()
        overlap = slack + self.cfg.clearance * TICK
        if extent_type == SYMMETRIC and height < face.depth - self.clear:
            spec = (0.0, (-height, height))
        elif extent_type == TWO_SIDES and overlap < face.depth - self.clear:
            spec = (0.0, (-overlap, height))
        else:
            extent_type, spec = ONE_SIDE, (-slack, (0.0, height + slack))
        step = self.step_on(face, shape, operation, spec[0], spec[1], extent_type, "boss", info)
        if step is None or not self.add(step):
            return False
        self.faces.remove(face)
        inverse = info[2].T
        bounds = shape.outline.mapped(inverse) if len(shape.loops) == 1 and _is_rectangle(shape.loops[0]) else None
        for support in shape.supports:
            self.faces.append(_Face(face.axis, face.sign, face.level + face.sign * height, support.mapped(inverse),
                                    height + face.depth, height + face.through, face.exact, face.group, bounds))
        return True

    def cut(self, face: _Face, through: bool) -> bool:
        """A through hole (or hole pattern) or a blind pocket into ``face``."""
        info, region = self.region_on(face)
        if region is None:
            return False
        slack = self.slack(face.exact)
        if through:
            depth = face.through + self.clear
        else:
            depth = self.snap(face.depth * self.uniform((0.25, 0.7)))
            if depth > face.depth - self.clear:
                return False
        plan = self.cut_spec(depth, slack, self.extent_type())
        if plan is None:
            return False
        extent_type, spec = plan[0], plan[1:]
        shapes = []
        room = self.target - len(self.steps)  # steps left to the drawn count
        if through and room >= 2 and self.rng.random() < 0.3:
            # A pattern of equal holes, one cut each (one profile per extrusion, as DeepCAD has them).
            count = int(self.rng.integers(2, min(room, 4) + 1))
            r = self.snap(min(region.width, region.height) * self.uniform((0.08, 0.18)), minimum=1)
            inner = region.shrunk(r)
            if inner is None:
                return False
            points = inner.corners() if count == 4 else [
                inner.center + (np.array([inner.width, 0]) if inner.width >= inner.height else np.array([0, inner.height]))
                * (k / (count - 1) - 0.5) for k in range(count)]
            points = [np.array([self.tick(c) for c in p]) for p in points]
            if min(np.linalg.norm(p - q) for i, p in enumerate(points) for q in points[i + 1:]) < 2 * r + self.clear:
                return False
            shapes = [Shape2D([[_circle(p, r)]], Box.around(p, 2 * r, 2 * r), [], []) for p in points]
        else:
            shape = self.feature_outline(region)
            if shape is None:
                return False
            shapes = [shape]
        steps = [self.step_on(face, shape, CUT, spec[0], spec[1], extent_type, "hole" if through else "pocket", info)
                 for shape in shapes]
        if any(s is None for s in steps) or len(self.steps) + len(steps) > MAX_N_EXT or \
                self.rows + sum(s.n_rows for s in steps) > MAX_TOTAL_LEN:
            return False
        for step in steps:
            self.add(step)
        if through:
            self.faces = [f for f in self.faces if f.group != face.group]
        else:
            self.faces.remove(face)
            for support in shapes[0].supports:
                floor = support.mapped(info[2].T)
                self.faces.append(_Face(face.axis, face.sign, face.level - face.sign * depth, floor,
                                        face.depth - depth, face.through - depth, face.exact, face.group))
        return True

    def notch(self, face: _Face) -> bool:
        """A rectangular cut across one edge (or across the whole face) of a rectangular face."""
        if face.bounds is None:
            return False
        info = self.placement(face.axis, face.level)
        bounds, over = face.bounds, self.clear
        along_u = self.rng.random() < 0.5
        length = bounds.width if along_u else bounds.height
        across = bounds.height if along_u else bounds.width
        width = self.snap(across * self.uniform((0.2, 0.45)), minimum=2)
        if self.rng.random() < 0.5:  # a groove across the whole face
            start, end = -over, length + over
        else:  # a notch into one edge
            deep = self.snap(length * self.uniform((0.2, 0.4)), minimum=2)
            start, end = (length - deep, length + over) if self.rng.random() < 0.5 else (-over, deep)
        middle = self.tick(across / 2 + (self.rng.random() - 0.5) * (across - width - 2 * self.clear))
        lo = (bounds.u0, bounds.v0)
        if along_u:
            box = Box(lo[0] + start, lo[1] + middle - width / 2, lo[0] + end, lo[1] + middle + width / 2)
        else:
            box = Box(lo[0] + middle - width / 2, lo[1] + start, lo[0] + middle + width / 2, lo[1] + end)
        shape = OUTLINES["rectangle"](box.mapped(info[2]), 0.0, self.rng)
        depth = self.snap(face.depth * self.uniform((0.25, 0.6)))
        if depth > face.depth - self.clear:
            return False
        plan = self.cut_spec(depth, self.slack(face.exact), self.extent_type())
        if plan is None:
            return False
        step = self.step_on(face, shape, CUT, plan[1], plan[2], plan[0], "notch", info)
        if step is None or not self.add(step):
            return False
        self.faces = [f for f in self.faces if f is not face and f.axis == 2]
        return True

    def extension(self, operation: int) -> bool:
        """A second prism on the base plane, overlapping the base at one of its straight sides and
        extruded to another height (DeepCAD's multi-profile extrudes decompose into these)."""
        sides = [s for s in self.base_sides if s in self.faces]
        if not sides:
            return False
        side = sides[int(self.rng.integers(len(sides)))]
        axis, sign = side.axis, side.sign
        room = HALF_CUBE - sign * side.level
        length = min(self.snap(self.uniform((0.15, 0.6)) * HALF_CUBE), self.snap(room, minimum=0))
        if length < 2 * self.cfg.snap * TICK:
            return False
        lo, hi = side.region.u0, side.region.u1  # along the side
        span = hi - lo
        if self.rng.random() < 0.5:
            a, b = lo, hi
        else:
            part = self.snap(span * self.uniform((0.3, 0.7)), minimum=2)
            if part >= span - 2 * self.clear:
                a, b = lo, hi
            else:
                middle = self.tick((lo + hi) / 2)
                a, b = middle - part / 2, middle + part / 2
        overlap = self.clear
        near, far = side.level - sign * overlap, side.level + sign * length
        if axis == 0:
            box = Box(min(near, far), a, max(near, far), b)
        else:
            box = Box(a, min(near, far), b, max(near, far))
        shape = OUTLINES["rectangle"](box, 0.0, self.rng)
        w_lo, w_hi = self.base_span
        base_height = w_hi - w_lo
        height = self.snap(base_height * float(self.rng.choice([0.4, 0.6, 1.6, 2.5, 3.5])), minimum=2)
        kind = self.extent_type()
        if w_lo < 0 < w_hi and kind == SYMMETRIC:
            e1 = min(self.snap(height / 2), HALF_CUBE)
            extent = (SYMMETRIC, e1, 0.0)
            span_w = (-e1, e1)
        else:
            up = w_hi > 0
            e1 = min(height, HALF_CUBE) * (1 if up else -1)
            extent = (ONE_SIDE, e1, 0.0)
            span_w = (min(0.0, e1), max(0.0, e1))
        if min(span_w[1], w_hi) - max(span_w[0], w_lo) < 2 * self.clear:
            return False
        step = _Step(self.base, np.zeros(3), shape, operation, *extent, "extension")
        if not self.add(step):
            return False
        self.faces.remove(side)
        # The part beyond the base's side carries the extension's own faces.
        outer = Box(min(side.level + sign * overlap, far), a, max(side.level + sign * overlap, far), b) if axis == 0 \
            else Box(a, min(side.level + sign * overlap, far), b, max(side.level + sign * overlap, far))
        height_w = span_w[1] - span_w[0]
        group = self.group()
        for face_sign, level in ((1, span_w[1]), (-1, span_w[0])):
            self.faces.append(_Face(2, face_sign, level, outer, height_w, height_w, self.base.exact, group, outer))
        self.faces.append(_Face(axis, sign, far, Box(a, span_w[0], b, span_w[1]), length, length + (
            self.base_shape.outline.width if axis == 0 else self.base_shape.outline.height), False, self.group()))
        return True

    def trimmable(self) -> bool:
        """Trims cut the corners of the body's bounding box: only where the base alone fills it, and
        once (a second trim would find the corners gone)."""
        untrimmed = all(step.operation != INTERSECT for step in self.steps)
        return untrimmed and bool(np.allclose(self.lo, self.base_box[0]) and np.allclose(self.hi, self.base_box[1]))

    def round_trim(self) -> bool:
        """Intersect with a prism parallel to the base that covers the body but its corners: a
        circle around the footprint's centre, reaching past its sides and short of its corners."""
        sharp = not any(isinstance(curve, Arc) for curve in self.base_shape.loops[0])
        if not self.trimmable() or self.base_name not in _CORNERED or not sharp:
            return False
        lo, hi = self.lo, self.hi
        half = (hi[:2] - lo[:2]) / 2
        center = np.array([self.tick(c) for c in (lo[:2] + hi[:2]) / 2])
        reach = max(half) + float(np.max(np.abs((lo[:2] + hi[:2]) / 2 - center)))
        diagonal = float(np.hypot(*half))
        if diagonal - reach < 4 * self.clear:
            return False
        radius = self.tick(reach + (diagonal - reach) * self.uniform((0.25, 0.7)))
        shape = Shape2D([[_circle(center, radius)]], Box.around(center, 2 * radius, 2 * radius), [], [])
        margin = self.clear
        extent_type = self.extent_type()
        middle = self.tick((lo[2] + hi[2]) / 2)
        if extent_type == SYMMETRIC or hi[2] - lo[2] + 2 * margin > MAX_EXTENT:
            origin, extent = middle, (SYMMETRIC, max(hi[2] - middle, middle - lo[2]) + margin, 0.0)
        else:
            origin, extent = lo[2] - margin, (ONE_SIDE, hi[2] - lo[2] + 2 * margin, 0.0)
        step = _Step(self.base, np.array([0.0, 0.0, origin]), shape, INTERSECT, *extent, "round trim")
        if not self.add(step):
            return False
        keep = Box.around(center, radius * math.sqrt(2), radius * math.sqrt(2))
        self.faces = [f for f in self.faces if f.axis == 2 and _inside(f.region, keep)]
        return True

    def profile_trim(self) -> bool:
        """Intersect with a prism perpendicular to the base (exact bases only): the body's side view
        with its upper (or lower) corners chamfered or rounded, or an arch over it."""
        if not self.base.exact or not self.trimmable():
            return False
        through_axis = int(self.rng.integers(2))
        b_axis = 1 - through_axis
        lo, hi = self.lo, self.hi
        margin = self.clear
        view = Box(lo[b_axis] - margin, lo[2] - margin, hi[b_axis] + margin, hi[2] + margin)
        body = Box(lo[b_axis], lo[2], hi[b_axis], hi[2])
        top = self.rng.random() < 0.7
        kind = self.rng.choice(["chamfer", "round", "arch"], p=[0.4, 0.4, 0.2])
        size = self.snap(min(body.width, body.height) * self.uniform((0.2, 0.45)), minimum=2)
        if kind == "arch":
            rise = self.snap(body.height * self.uniform((0.15, 0.35)), minimum=2)
            chord = view.width
            radius = (chord ** 2 / 4 + rise ** 2) / (2 * rise)
            apex = view.v1 if top else view.v0
            spring = apex - rise if top else apex + rise
            center_v = apex - radius if top else apex + radius
            uc = (view.u0 + view.u1) / 2
            if top:
                loop = [_line((view.u0, view.v0), (view.u1, view.v0)), _line((view.u1, view.v0), (view.u1, spring)),
                        _arc((view.u1, spring), (view.u0, spring), (uc, center_v), True),
                        _line((view.u0, spring), (view.u0, view.v0))]
            else:
                loop = [_arc((view.u0, spring), (view.u1, spring), (uc, center_v), True),
                        _line((view.u1, spring), (view.u1, view.v1)), _line((view.u1, view.v1), (view.u0, view.v1)),
                        _line((view.u0, view.v1), (view.u0, spring))]
        elif kind == "chamfer":  # cut at 45 degrees, ``size`` into the body at its corners
            c = size + margin
            u0, v0, u1, v1 = view.u0, view.v0, view.u1, view.v1
            points = [(u0, v0), (u1, v0), (u1, v1 - c), (u1 - c, v1), (u0 + c, v1), (u0, v1 - c)] if top else \
                [(u0 + c, v0), (u1 - c, v0), (u1, v0 + c), (u1, v1), (u0, v1), (u0, v0 + c)]
            loop = _rounded_polygon(points, [0] * 6)
        else:  # rounded: a fillet this large passes inside the body's corner, not only the view's
            radius = size + 4 * margin
            if 2 * radius > min(view.width, view.height):
                return False
            loop = _rounded_polygon(view.corners(), [0.0, 0.0, radius, radius] if top else [radius, radius, 0.0, 0.0])
        frame, origin, matrix = self.placement(through_axis, lo[through_axis] - margin)
        loop_shape = Shape2D([loop], view, [], [])
        shape = _map_shape(loop_shape, matrix)
        extent_type = self.extent_type()
        length = hi[through_axis] - lo[through_axis]
        if extent_type == SYMMETRIC or length + 2 * margin > MAX_EXTENT:
            middle = self.tick((lo[through_axis] + hi[through_axis]) / 2)
            origin[through_axis] = middle
            half = max(hi[through_axis] - middle, middle - lo[through_axis]) + margin
            extent = (SYMMETRIC, half, 0.0)
        else:
            s = self.along_normal(frame, through_axis, 1)
            extent = (ONE_SIDE, s * (length + 2 * margin), 0.0)
        step = _Step(frame, origin, shape, INTERSECT, *extent, "profile trim")
        if not self.add(step):
            return False
        self.faces = [f for f in self.faces if f.axis == 2 and f.sign == (-1 if top else 1)]
        return True

    # --------------------------------------------------------------------------- drive
    def draw(self) -> List[_Step]:
        self.draw_base()
        self.target = int(self.rng.integers(self.cfg.n_extrusions[0], self.cfg.n_extrusions[1] + 1))
        tries = 0
        while len(self.steps) < self.target and tries < 12:
            tries += 1
            operation = BOOLEAN_CODES[_choice(self.rng, self.cfg.booleans)]
            if operation in (JOIN, NEW_BODY):
                use_extension = self.base_sides and self.rng.random() < 0.35
                if use_extension:
                    self.extension(operation)
                    continue
                faces = self.faces
                if faces:
                    self.boss(faces[int(self.rng.integers(len(faces)))], operation)
            elif operation == CUT:
                faces = self.faces
                if not faces:
                    continue
                face = faces[int(self.rng.integers(len(faces)))]
                kind = self.rng.choice(["hole", "pocket", "notch"], p=[0.5, 0.3, 0.2])
                if kind == "notch" and face.bounds is not None:
                    self.notch(face)
                else:
                    self.cut(face, through=kind != "pocket")
            else:
                if self.rng.random() < 0.5:
                    self.profile_trim() or self.round_trim()
                else:
                    self.round_trim() or self.profile_trim()
        return self.steps


# Base outlines with material in the corners of their bounding box (where a round trim cuts).
_CORNERED = ("rectangle", "l_shape", "t_shape", "u_shape", "gable", "trapezoid")


def _is_rectangle(loop: List[Curve]) -> bool:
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


def _loop_box(loop: List[Curve]) -> Box:
    corners = np.concatenate([curve.bbox for curve in loop], axis=0)
    return Box(*corners.min(axis=0), *corners.max(axis=0))


# ---------------------------------------------------------------------------- encode
def _curve_span(curve: Curve, direction: np.ndarray) -> Tuple[float, float]:
    """min and max of ``point . direction`` over a curve (arcs and circles exactly)."""
    if isinstance(curve, Line):
        values = [float(curve.start @ direction), float(curve.end @ direction)]
        return min(values), max(values)
    norm = float(np.linalg.norm(direction))
    center = float(curve.center @ direction)
    if isinstance(curve, Circle):
        return center - curve.radius * norm, center + curve.radius * norm
    values = [float(curve.start @ direction), float(curve.end @ direction)]
    if norm > 0:
        start, end = (curve.start, curve.end) if cross2(curve.mid - curve.start, curve.end - curve.start) > 0 \
            else (curve.end, curve.start)  # read the arc counter-clockwise
        a_start = math.atan2(*(start - curve.center)[::-1])
        sweep = (math.atan2(*(end - curve.center)[::-1]) - a_start) % (2 * math.pi)
        for sign in (-1.0, 1.0):
            extreme = math.atan2(*(sign * direction)[::-1])
            if (extreme - a_start) % (2 * math.pi) <= sweep:
                values.append(center + sign * curve.radius * norm)
    return min(values), max(values)


def _world_box(steps: List[_Step], base: Frame, offset: np.ndarray) -> np.ndarray:
    """(2, 3) [min, max] corner of the union of the joined prisms, cut down by the intersected
    ones (cuts are assumed not to remove a whole extreme; the check verifies the built solid)."""
    to_world = base.local_axes().T  # local (u, v, w) -> world
    box: Optional[np.ndarray] = None
    for step in steps:
        if step.operation == CUT:
            continue
        origin = offset + to_world @ step.origin
        a, b = step.interval()
        lows, highs = [], []
        for k in range(3):
            direction = np.array([step.frame.x_axis[k], step.frame.y_axis[k]])
            spans = [_curve_span(curve, direction) for curve in step.shape.loops[0]]
            along = sorted((a * step.frame.normal[k], b * step.frame.normal[k]))
            lows.append(origin[k] + min(s[0] for s in spans) + along[0])
            highs.append(origin[k] + max(s[1] for s in spans) + along[1])
        prism = np.array([lows, highs])
        if box is None:
            box = prism
        elif step.operation == INTERSECT:
            box = np.array([np.maximum(box[0], prism[0]), np.minimum(box[1], prism[1])])
        else:
            box = np.array([np.minimum(box[0], prism[0]), np.maximum(box[1], prism[1])])
    assert box is not None
    return box


def _fit_offset(box: np.ndarray, base: Frame) -> np.ndarray:
    """An in-plane shift of an exact design whose largest |coordinate| falls short of 0.75 so that
    it reaches 0.75 (levels along the base normal keep their ticks)."""
    extreme = float(np.max(np.abs(box)))
    offset = np.zeros(3)
    if abs(extreme - HALF_CUBE) <= 1e-9:
        return offset
    if extreme > HALF_CUBE:
        raise ProgramRejected(f"design exceeds the normalization cube ({extreme:.4f} > {HALF_CUBE})")
    in_plane = [k for k in range(3) if abs(base.normal[k]) < 0.5]
    k = max(in_plane, key=lambda axis: box[1, axis] - box[0, axis])
    offset[k] = HALF_CUBE - box[1, k] if abs(box[1, k]) >= abs(box[0, k]) else -HALF_CUBE - box[0, k]
    return offset


def _extrude(step: _Step, base: Frame, offset: np.ndarray) -> Extrude:
    """The step as DeepCAD's json path builds an Extrude: canonical profile on the canvas, the plane
    from its JSON-style axes, the 3-D start point as sketch_pos and the profile's half-size."""
    loops = [Loop.from_curves(curves) for curves in step.shape.loops]
    profile = Profile.from_loops(loops)
    if profile.loops[0] is not loops[0]:
        raise ProgramRejected(f"{step.feature}: the outer loop is not first in DeepCAD's loop order")
    origin = offset + base.local_axes().T @ step.origin
    start = profile.start
    sketch_pos = origin + start[0] * step.frame.x_axis + start[1] * step.frame.y_axis
    return Extrude(profile.normalized(), step.frame.plane, step.operation, step.extent_type, float(step.extent_one),
                   float(step.extent_two), sketch_pos, float(profile.bbox_size))


def _encode_design(steps: List[_Step], base: Frame) -> np.ndarray:
    """Design -> (N, 17) vector through the representation's own json2vec path."""
    box = _world_box(steps, base, np.zeros(3))
    offset = _fit_offset(box, base) if base.exact else np.zeros(3)
    box = box + offset
    extrudes = tuple(_extrude(step, base, offset) for step in steps)
    sequence = CADSequence(extrudes, np.array([box[1], box[0]]))  # DeepCAD's bbox: [max_point, min_point]
    return sequence.normalized().quantized().to_vector()


# ----------------------------------------------------------------------------- check
MIN_BODY_VOLUME = 1e-3  # normalized units^3; the smallest base drawn is about 0.01
MIN_FEATURE_VOLUME = (4 * TICK) ** 3  # a step changing less than a 4-code cube of material does nothing visible
EXTREME_TOLERANCE = 3 * TICK  # quantization moves the solid's extreme by up to about two codes


@dataclass(frozen=True)
class ProgramCheck:
    """What the check measured: the volume after each extrusion and the largest |coordinate|."""

    volumes: Tuple[float, ...]
    extreme: float


def _bounding_box(shape) -> np.ndarray:
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    return np.array(box.Get()).reshape(2, 3)


def check_program(vec: np.ndarray) -> ProgramCheck:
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
    volumes: List[float] = []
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


# ------------------------------------------------------------------------------- API
Entropy = Union[int, Sequence[int]]


def program_id(seed: int, index: int) -> str:
    """``synth/SSSS_IIIIIIII``: the last part (file names) is unique across seeds and indices."""
    return f"synth/{seed:04d}_{index:08d}"


@dataclass
class SynthProgram:
    """One accepted program: ``features`` names what each extrusion is (base, boss, hole, ...);
    ``rejections`` the reasons of the draws before it (``attempts`` = len(rejections) + 1)."""

    id: str
    vector: np.ndarray
    features: List[str]
    attempts: int
    rejections: List[str]


def draw_program(rng: np.random.Generator, config: SynthConfig) -> Tuple[np.ndarray, List[str]]:
    """One draw: design, encode and check -> (vector, feature names); ProgramRejected (or
    another CadError from the representation) when the draw is not a valid program."""
    designer = _Designer(rng, config)
    steps = designer.draw()
    vec = _encode_design(steps, designer.base)
    check_program(vec)
    return vec, [step.feature for step in steps]


def _attempt_rng(entropy: Entropy, attempt: int) -> np.random.Generator:
    base = [entropy] if isinstance(entropy, (int, np.integer)) else list(entropy)
    return np.random.default_rng([*(int(e) for e in base), attempt])


def _draw_attempt(entropy: Entropy, attempt: int, config: SynthConfig) -> Tuple[Optional[np.ndarray], List[str], str]:
    """(vector, features, "") for an accepted draw, (None, [], reason) for a rejected one."""
    from cadrecon.cad.kernel import KernelError

    try:
        vec, features = draw_program(_attempt_rng(entropy, attempt), config)
    except (CadError, KernelError) as error:
        return None, [], f"{type(error).__name__}: {error.reason}"
    return vec, features, ""


def _synthesize(entropy: Entropy, config: SynthConfig, data_id: str) -> SynthProgram:
    rejections: List[str] = []
    for attempt in range(config.max_attempts):
        vec, features, reason = _draw_attempt(entropy, attempt, config)
        if vec is not None:
            return SynthProgram(data_id, vec, features, attempt + 1, rejections)
        rejections.append(reason)
    raise ProgramRejected(f"no valid program in {config.max_attempts} draws; last: {rejections[-1]}", source=data_id)


def generate_program(seed: Union[Entropy, np.random.Generator] = 0, config: Optional[SynthConfig] = None) -> CADSequence:
    """One checked program as a quantized CADSequence (``to_vector()`` gives its vector).

    ``seed``: an int or a sequence of ints (draw ``k`` uses ``default_rng([*seed, k])``), or a
    Generator (draws continue from its state).
    """
    config = config or SynthConfig()
    if isinstance(seed, np.random.Generator):
        from cadrecon.cad.kernel import KernelError

        reason = ""
        for _ in range(config.max_attempts):
            try:
                return CADSequence.from_vector(draw_program(seed, config)[0])
            except (CadError, KernelError) as error:
                reason = error.reason
        raise ProgramRejected(f"no valid program in {config.max_attempts} draws; last: {reason}")
    return CADSequence.from_vector(_synthesize(seed, config, "").vector)


def synthesize(index: int, seed: int = 0, config: Optional[SynthConfig] = None) -> SynthProgram:
    """Program ``index`` of the stream of ``seed``: the same whatever else is generated."""
    return _synthesize((seed, index), config or SynthConfig(), program_id(seed, index))


@dataclass(frozen=True)
class _AttemptTask:
    """Pool task: (index, attempt) -> (vector or None, features, rejection reason)."""

    seed: int
    config: SynthConfig

    def __call__(self, task: Tuple[int, int]) -> Tuple[Optional[np.ndarray], List[str], str]:
        index, attempt = task
        return _draw_attempt((self.seed, index), attempt, self.config)


def synthesize_many(n: int, seed: int = 0, config: Optional[SynthConfig] = None, workers: int = 1, start: int = 0,
                    timeout_s: float = 120.0, batch: int = 256) -> Iterator[SynthProgram]:
    """Programs ``start .. start + n - 1`` of the stream of ``seed``, in index order.

    With ``workers > 1`` draws run in a :class:`cadrecon.cad.pool.WorkerPool`, a batch of indices
    at a time, one draw per task; a draw that hangs past ``timeout_s`` or crashes its worker
    counts as rejected, so OpenCASCADE failures cost one draw. Results do not depend on
    ``workers`` (only a draw that crashes or hangs OpenCASCADE, which one process does not
    survive, would make a difference).
    """
    config = config or SynthConfig()
    if n < 0 or start < 0 or seed < 0:
        raise ValueError(f"n, start and seed must be >= 0, got {n}, {start}, {seed}")
    indices = range(start, start + n)
    if workers <= 1:
        for index in indices:
            yield synthesize(index, seed, config)
        return
    from cadrecon.cad.pool import WorkerPool

    task = _AttemptTask(seed, config)
    with WorkerPool(workers=workers, timeout_s=timeout_s) as pool:
        for first in range(0, n, batch):
            pending = {index: 0 for index in indices[first:first + batch]}
            rejections: Dict[int, List[str]] = {index: [] for index in pending}
            done: Dict[int, SynthProgram] = {}
            while pending:
                tasks = sorted(pending.items())
                for result in pool.imap_unordered(task, tasks):
                    index, attempt = tasks[result.index]
                    if result.ok and result.value[0] is not None:
                        vec, features, _ = result.value
                        done[index] = SynthProgram(program_id(seed, index), vec, features, attempt + 1,
                                                   rejections[index])
                        del pending[index]
                        continue
                    if result.status == "failed":  # the draw raised something else: a bug, not a rejection
                        raise RuntimeError(f"{program_id(seed, index)} draw {attempt}: {result.reason}")
                    reason = result.value[2] if result.ok else f"{result.status}: {result.reason}"
                    rejections[index].append(reason)
                    if attempt + 1 >= config.max_attempts:
                        raise ProgramRejected(f"no valid program in {config.max_attempts} draws; last: {reason}",
                                              source=program_id(seed, index))
                    pending[index] = attempt + 1
            for index in sorted(done):
                yield done[index]


def generate_programs(n: int, seed: int = 0, config: Optional[SynthConfig] = None, workers: int = 1,
                      start: int = 0) -> Iterator[Tuple[str, np.ndarray]]:
    """(id, vector) of programs ``start .. start + n - 1`` of the stream of ``seed``, in order;
    vectors are int64 (N, 17), unpadded, ending with EOS, like DeepCAD's ``cad_vec``."""
    for program in synthesize_many(n, seed, config, workers, start):
        yield program.id, program.vector
