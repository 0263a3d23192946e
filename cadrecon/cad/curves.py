"""Sketch curves (Line, Arc, Circle) on the 2-D canvas, as DeepCAD's ``cadlib/curves.py`` has them.

A curve is immutable: ``transformed``, ``reversed`` and ``quantized`` return new curves. Points are
(2,) arrays in sketch-local units (read from JSON), on the 256 canvas after
:meth:`Profile.normalized`, and int64 codes once quantized. Every arithmetic step that feeds a
code repeats DeepCAD's operation order, so the codes are bit-identical to DeepCAD's.

Start points are implicit in the vector: each curve starts where the previous one ends, so
decoding needs the previous end point (:func:`curve_from_vector`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cadrecon.cad import quantization as Q
from cadrecon.cad.constants import ARC_IDX, CIRCLE_IDX, LINE_IDX, N_ARGS_EXT, PAD_VAL
from cadrecon.cad.errors import InvalidVector, MalformedSource, UnsupportedEntity, checked_lengths
from cadrecon.cad.geometry import ArcGeom, CircleGeom, LineGeom


def cross2(a: np.ndarray, b: np.ndarray):
    """z of the 3-D cross product of two 2-D vectors (``np.cross`` on 2-vectors, without its
    deprecation warning; same operations, so the same bits)."""
    return a[0] * b[1] - a[1] * b[0]


def angle_to_x_axis(unit: np.ndarray) -> float:
    """Angle in [0, 2 pi) of a unit vector from +x, by quadrant with ``asin`` (DeepCAD's
    ``angle_from_vector_to_x``; its exact float behaviour decides arc bounding boxes)."""
    if unit[0] >= 0:
        return math.asin(unit[1]) if unit[1] >= 0 else 2.0 * math.pi - math.asin(-unit[1])
    return math.pi - math.asin(unit[1]) if unit[1] >= 0 else math.pi + math.asin(-unit[1])


def _xy(point: dict, what: str) -> np.ndarray:
    try:
        xy = np.array([float(point["x"]), float(point["y"])])
    except (KeyError, TypeError, ValueError) as exc:
        raise MalformedSource(f"{what}: expected a point with numeric x, y, got {point!r}") from exc
    checked_lengths(xy, what)
    return xy


def _row(command: int, sketch_args: list) -> np.ndarray:
    return np.array([command, *sketch_args, *[PAD_VAL] * N_ARGS_EXT], dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Line:
    start: np.ndarray
    end: np.ndarray

    @staticmethod
    def from_dict(stat: dict) -> Line:
        return Line(_xy(stat["start_point"], "Line3D start_point"), _xy(stat["end_point"], "Line3D end_point"))

    @property
    def bbox(self) -> np.ndarray:
        """(2, 2): [min, max]."""
        points = np.stack([self.start, self.end], axis=0)
        return np.stack([points.min(axis=0), points.max(axis=0)], axis=0)

    def direction(self, from_start: bool = True) -> np.ndarray:
        return self.end - self.start

    def reversed(self) -> Line:
        return Line(self.end, self.start)

    def transformed(self, translate, scale) -> Line:
        return Line((self.start + translate) * scale, (self.end + translate) * scale)

    def quantized(self) -> Line:
        return Line(Q.to_code(self.start), Q.to_code(self.end))

    def to_vector(self) -> np.ndarray:
        return _row(LINE_IDX, [self.end[0], self.end[1], PAD_VAL, PAD_VAL, PAD_VAL])

    def to_geometry(self, translate, scale) -> LineGeom | None:
        """Local geometry; None for a zero-length line, which DeepCAD leaves out of the wire."""
        line = self.transformed(translate, scale)
        if np.allclose(line.start, line.end):
            return None
        return LineGeom(line.start, line.end)


@dataclass(frozen=True, eq=False)
class Arc:
    """DeepCAD's arc: end points, a point halfway along (``mid``), centre, radius, and the start
    and end angles that give the sweep code (radians, or 8-bit codes once quantized).

    ``ccw`` is the vector's ``f`` flag (1: counter-clockwise from start to end). It is None until
    the arc is quantized: DeepCAD derives it from the *rounded* start, mid and end points, and a
    quantized arc keeps it because rounded points can no longer give it back (a tiny arc whose end
    points round to the same code).
    """

    start: np.ndarray
    end: np.ndarray
    mid: np.ndarray
    center: np.ndarray
    radius: float
    start_angle: float
    end_angle: float
    ccw: int | None = None

    @staticmethod
    def from_dict(stat: dict) -> Arc:
        center = _xy(stat["center_point"], "Arc3D center_point")
        ref_vec = _xy(stat["reference_vector"], "Arc3D reference_vector")
        try:
            radius, start_angle, end_angle = (float(stat[k]) for k in ("radius", "start_angle", "end_angle"))
        except (TypeError, ValueError) as exc:
            raise MalformedSource(f"Arc3D: non-numeric radius or angle in {stat!r}") from exc
        checked_lengths((radius, start_angle, end_angle), "Arc3D radius or angle")
        # The mid point is computed once from the JSON angles and then moves with the arc.
        mid_angle = (start_angle + end_angle) / 2
        rotation = np.array([[np.cos(mid_angle), -np.sin(mid_angle)],
                             [np.sin(mid_angle), np.cos(mid_angle)]])
        mid = center + rotation @ ref_vec * radius
        return Arc(_xy(stat["start_point"], "Arc3D start_point"), _xy(stat["end_point"], "Arc3D end_point"),
                   mid, center, radius, start_angle, end_angle)

    @staticmethod
    def from_chord(start: np.ndarray, end: np.ndarray, sweep_code: int, ccw: int) -> Arc:
        """The quantized arc of a vector row (DeepCAD's ``Arc.from_vector``): centre on the side
        given by ``ccw``, radius from the chord and the sweep. Coincident end points give a
        degenerate arc (DeepCAD decodes it as a zero-length line)."""
        sweep = Q.code_to_sweep(sweep_code)
        chord = end - start
        chord_length = np.linalg.norm(chord)
        if chord_length == 0:
            origin = start.astype(float)
            return Arc(start, end, origin, origin, 0.0, 0, int(sweep_code), int(ccw))
        radius = (chord_length / 2) / np.sin(sweep / 2)
        chord_mid = (start + end) / 2
        normal = np.array([chord[1], -chord[0]])  # np.cross(chord, [0, 0, 1])[:2]
        normal = normal / np.linalg.norm(normal)
        if ccw == 0:
            normal = -normal
        center = chord_mid - normal * (radius * np.cos(sweep / 2))
        ref_vec = (end - center) if ccw == 0 else (start - center)
        ref_vec = ref_vec / np.linalg.norm(ref_vec)
        mid_angle = sweep / 2
        rotation = np.array([[np.cos(mid_angle), -np.sin(mid_angle)],
                             [np.sin(mid_angle), np.cos(mid_angle)]])
        mid = center + rotation @ ref_vec * radius
        return Arc(start, end, mid, center, radius, 0, int(sweep_code), int(ccw))

    @property
    def degenerate(self) -> bool:
        """A quantized arc whose end points share a code: no geometry."""
        return self.ccw is not None and bool(np.array_equal(self.start, self.end))

    def _angles_counterclockwise(self, eps: float = 1e-8) -> tuple[float, float]:
        """Start and end angle of the arc read counter-clockwise (end > start, possibly start < 0)."""
        angle_s, angle_m, angle_e = (
            angle_to_x_axis((p - self.center) / (np.linalg.norm(p - self.center) + eps))
            for p in (self.start, self.mid, self.end))
        angle_s, angle_e = min(angle_s, angle_e), max(angle_s, angle_e)
        if not angle_s < angle_m < angle_e:
            angle_s, angle_e = angle_e - np.pi * 2, angle_s
        return angle_s, angle_e

    @property
    def bbox(self) -> np.ndarray:
        """(2, 2): [min, max]; includes every axis-extreme point the arc passes."""
        points = [self.start, self.end]
        if not self.degenerate:
            s, e = self._angles_counterclockwise()
            cx, cy, r = self.center[0], self.center[1], self.radius
            if s < 0 < e:
                points.append(np.array([cx + r, cy]))
            if s < np.pi / 2 < e or s < -np.pi / 2 * 3 < e:
                points.append(np.array([cx, cy + r]))
            if s < np.pi < e or s < -np.pi < e:
                points.append(np.array([cx - r, cy]))
            if s < np.pi / 2 * 3 < e or s < -np.pi / 2 < e:
                points.append(np.array([cx, cy - r]))
        points = np.stack(points, axis=0)
        return np.stack([points.min(axis=0), points.max(axis=0)], axis=0)

    def direction(self, from_start: bool = True) -> np.ndarray:
        return self.mid - self.start if from_start else self.end - self.mid

    def reversed(self) -> Arc:
        # The mid point (hence the geometry) stays; only the travel direction and its flag flip.
        # A degenerate arc is a point: it has no direction to reverse and keeps its flag.
        if self.degenerate:
            return self
        ccw = None if self.ccw is None else 1 - self.ccw
        return Arc(self.end, self.start, self.mid, self.center, self.radius,
                   self.start_angle, self.end_angle, ccw)

    def transformed(self, translate, scale) -> Arc:
        return Arc((self.start + translate) * scale, (self.end + translate) * scale,
                   (self.mid + translate) * scale, (self.center + translate) * scale,
                   abs(self.radius * scale), self.start_angle, self.end_angle, self.ccw)

    def quantized(self) -> Arc:
        start, mid, end = Q.to_code(self.start), Q.to_code(self.mid), Q.to_code(self.end)
        ccw = int(cross2(mid - start, end - start) >= 0)
        start_code, end_code = Q.sweep_to_code([self.start_angle, self.end_angle])
        sweep_code = max(abs(int(start_code) - int(end_code)), 1)
        return Arc.from_chord(start, end, sweep_code, ccw)

    def to_vector(self) -> np.ndarray:
        if self.ccw is None:
            raise ValueError("Arc.to_vector needs a quantized arc (call quantized() first)")
        sweep_code = max(abs(self.start_angle - self.end_angle), 1)
        return _row(ARC_IDX, [self.end[0], self.end[1], sweep_code, self.ccw, PAD_VAL])

    def to_geometry(self, translate, scale) -> ArcGeom | None:
        if self.degenerate:
            return None
        arc = self.transformed(translate, scale)
        return ArcGeom(arc.start, arc.mid, arc.end)


@dataclass(frozen=True, eq=False)
class Circle:
    center: np.ndarray
    radius: float

    @staticmethod
    def from_dict(stat: dict) -> Circle:
        try:
            radius = float(stat["radius"])
        except (TypeError, ValueError) as exc:
            raise MalformedSource(f"Circle3D: non-numeric radius {stat.get('radius')!r}") from exc
        checked_lengths((radius,), "Circle3D radius")
        return Circle(_xy(stat["center_point"], "Circle3D center_point"), radius)

    @property
    def start(self) -> np.ndarray:
        """The implicit start point: the leftmost point of the circle."""
        return np.array([self.center[0] - self.radius, self.center[1]])

    @property
    def end(self) -> np.ndarray:
        return np.array([self.center[0] + self.radius, self.center[1]])

    @property
    def bbox(self) -> np.ndarray:
        return np.stack([self.center - self.radius, self.center + self.radius], axis=0)

    def direction(self, from_start: bool = True) -> np.ndarray:
        return self.center - self.start

    def reversed(self) -> Circle:
        return self

    def transformed(self, translate, scale) -> Circle:
        return Circle((self.center + translate) * scale, self.radius * scale)

    def quantized(self) -> Circle:
        return Circle(Q.to_code(self.center), int(Q.to_code(self.radius, low=1)))

    def to_vector(self) -> np.ndarray:
        return _row(CIRCLE_IDX, [self.center[0], self.center[1], PAD_VAL, PAD_VAL, self.radius])

    def to_geometry(self, translate, scale) -> CircleGeom:
        circle = self.transformed(translate, scale)
        return CircleGeom(circle.center, abs(float(circle.radius)))


Curve = Line | Arc | Circle

_FROM_DICT = {"Line3D": Line.from_dict, "Arc3D": Arc.from_dict, "Circle3D": Circle.from_dict}


def curve_from_dict(stat: dict) -> Curve:
    """One entry of a JSON loop's ``profile_curves``; only the sketch-local x, y are used."""
    kind = stat.get("type") if isinstance(stat, dict) else None
    if kind not in _FROM_DICT:
        raise UnsupportedEntity("curve type", kind)
    try:
        return _FROM_DICT[kind](stat)
    except KeyError as exc:
        raise MalformedSource(f"{kind} curve {stat.get('curve', '?')!r}: missing key {exc}") from exc


def _check_codes(row: np.ndarray, index: int, names: tuple[str, ...], columns: tuple[int, ...],
                 low: int = 0, high: int = Q.CODE_MAX) -> None:
    for name, column in zip(names, columns):
        if not low <= row[column] <= high:
            raise InvalidVector(f"{name} = {row[column]} outside [{low}, {high}]", index)


def curve_from_vector(row: np.ndarray, start: np.ndarray, index: int) -> Curve:
    """Decode one curve row (int64, validated width) that starts at ``start``; ``index`` is the row
    number reported in errors."""
    command = row[0]
    if command == LINE_IDX:
        _check_codes(row, index, ("x", "y"), (1, 2))
        return Line(start, row[1:3].copy())
    if command == ARC_IDX:
        _check_codes(row, index, ("x", "y"), (1, 2))
        _check_codes(row, index, ("alpha",), (3,), low=1)
        _check_codes(row, index, ("f",), (4,), high=1)
        return Arc.from_chord(start, row[1:3].copy(), int(row[3]), int(row[4]))
    if command == CIRCLE_IDX:
        _check_codes(row, index, ("x", "y"), (1, 2))
        _check_codes(row, index, ("r",), (5,), low=1)
        return Circle(row[1:3].copy(), int(row[5]))
    raise InvalidVector(f"command {command} where a curve (Line 0, Arc 1, Circle 2) is expected", index)

