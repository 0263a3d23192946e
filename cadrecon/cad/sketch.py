"""Sketch loops and profiles (DeepCAD's ``cadlib/sketch.py``), immutable.

Construction through ``from_curves`` / ``from_loops`` (and so ``from_dict`` / ``from_vector``)
puts them in DeepCAD's canonical order, as DeepCAD's constructors do: a loop's curves chain
head to tail from the leftmost start point, mostly counter-clockwise; a profile's loops are
sorted by the minimum corner of their bounding boxes (x first, then y), and the first loop is
the outer boundary when the solid is built.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cadrecon.cad import quantization as Q
from cadrecon.cad.constants import EOS_IDX, MAX_N_CURVES, MAX_N_LOOPS, SOL_IDX, SOL_VEC
from cadrecon.cad.curves import Circle, Curve, cross2, curve_from_dict, curve_from_vector
from cadrecon.cad.errors import EmptyProgram, InvalidVector, LimitExceeded, MalformedSource
from cadrecon.cad.geometry import CurveGeom


def _bbox_of(parts) -> np.ndarray:
    corners = np.concatenate([part.bbox for part in parts], axis=0)
    return np.stack([corners.min(axis=0), corners.max(axis=0)], axis=0)


def _allclose(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.allclose(a, b)`` for two 2-D points (same formula and defaults, without its overhead)."""
    return all(abs(float(p) - float(q)) <= 1e-08 + 1e-05 * abs(float(q)) for p, q in zip(a, b))


def _canonical_curve_order(curves: Sequence[Curve]) -> list[Curve]:
    """DeepCAD's ``Loop.reorder``, step for step (its tolerances and tie-breaks decide codes)."""
    curves = list(curves)
    if len(curves) <= 1:
        return curves
    # Flip curves so that they chain head to tail.
    if _allclose(curves[0].start, curves[1].start) or _allclose(curves[0].start, curves[1].end):
        curves[0] = curves[0].reversed()
    first, sx, sy = -1, 10000, 10000
    for i in range(len(curves)):
        if i < len(curves) - 1 and _allclose(curves[i].end, curves[i + 1].end):
            curves[i + 1] = curves[i + 1].reversed()
        x, y = np.round(curves[i].start[0], 6), np.round(curves[i].start[1], 6)
        if x < np.round(sx, 6) or (x == np.round(sx, 6) and y < np.round(sy, 6)):
            first = i
            sx, sy = curves[i].start
    curves = curves[first:] + curves[:first]
    # Mostly counter-clockwise: judged on the turn from the last curve into the first. A tie (0:
    # collinear directions at the start vertex, e.g. a zero-area loop) reverses the loop, and the reversed
    # loop ties again, so each decoding flips it: not idempotent there, exactly as DeepCAD.
    if isinstance(curves[0], Circle) or isinstance(curves[-1], Circle):
        return curves
    if cross2(curves[-1].direction(from_start=False), curves[0].direction()) <= 0:
        curves = [curve.reversed() for curve in reversed(curves)]
    return curves


def _listed(stat: dict, key: str, owner: str, members: str, where: str) -> list:
    """The non-empty list ``stat[key]`` of a DeepCAD json entity, or the error that names it."""
    items = stat.get(key) if isinstance(stat, dict) else None
    if not isinstance(items, list):
        raise MalformedSource(f"{where}: {owner} without a '{key}' list")
    if not items:
        raise EmptyProgram(f"{where}: {owner} has no {members}")
    return items


@dataclass(frozen=True, eq=False)
class Loop:
    """A closed chain of curves; a circle is a loop on its own."""

    curves: tuple

    @staticmethod
    def from_curves(curves: Sequence[Curve]) -> Loop:
        return Loop(tuple(_canonical_curve_order(curves)))

    @staticmethod
    def from_dict(stat: dict, where: str) -> Loop:
        curves = _listed(stat, "profile_curves", "loop", "curves", where)
        return Loop.from_curves([curve_from_dict(item) for item in curves])

    @staticmethod
    def from_vector(rows: np.ndarray, first_row: int) -> Loop:
        """Curve rows of one loop (its SOL excluded); the first curve starts at the last one's end."""
        start = rows[-1, 1:3].copy()
        curves = []
        for k, row in enumerate(rows):
            curves.append(curve_from_vector(row, start, first_row + k))
            start = row[1:3].copy()
        return Loop.from_curves(curves)

    @property
    def start(self) -> np.ndarray:
        return self.curves[0].start

    @property
    def bbox(self) -> np.ndarray:
        return _bbox_of(self.curves)

    def transformed(self, translate, scale) -> Loop:
        return Loop(tuple(curve.transformed(translate, scale) for curve in self.curves))

    def quantized(self) -> Loop:
        return Loop(tuple(curve.quantized() for curve in self.curves))

    def to_vector(self) -> np.ndarray:
        """(1 + n_curves, 17): SOL then one row per curve."""
        return np.stack([SOL_VEC.astype(np.int64)] + [curve.to_vector() for curve in self.curves], axis=0)

    def to_geometry(self, translate, scale) -> list[CurveGeom]:
        geometry = (curve.to_geometry(translate, scale) for curve in self.curves)
        return [g for g in geometry if g is not None]


def _canonical_loop_order(loops: Sequence[Loop]) -> list[Loop]:
    if len(loops) <= 1:
        return list(loops)
    mins = np.stack([loop.bbox[0] for loop in loops], axis=0).round(6)
    return [loops[i] for i in np.lexsort(mins.T[[1, 0]])]


@dataclass(frozen=True, eq=False)
class Profile:
    """A closed region: the first loop bounds it, the others are holes."""

    loops: tuple

    @staticmethod
    def from_loops(loops: Sequence[Loop]) -> Profile:
        return Profile(tuple(_canonical_loop_order(loops)))

    @staticmethod
    def from_dict(stat: dict, where: str) -> Profile:
        loops = _listed(stat, "loops", "profile", "loops", where)
        return Profile.from_loops([Loop.from_dict(item, f"{where}, loop {j}") for j, item in enumerate(loops)])

    @staticmethod
    def from_vector(rows: np.ndarray, first_row: int) -> Profile:
        """The sketch rows of one block (from its first SOL up to, without, its Ext).

        As DeepCAD's ``Profile.from_vector``: rows after an EOS are ignored, loops are split at SOL
        rows, and loops without curves are dropped.
        """
        commands = rows[:, 0]
        eos = np.flatnonzero(commands == EOS_IDX)
        end = int(eos[0]) if eos.size else len(rows)
        bounds = np.flatnonzero(commands[:end] == SOL_IDX).tolist() + [end]
        loops = [Loop.from_vector(rows[a + 1:b], first_row + a + 1)
                 for a, b in zip(bounds[:-1], bounds[1:]) if b > a + 1]
        if not loops:
            raise InvalidVector("sketch has no curves", first_row)
        return Profile.from_loops(loops)

    @property
    def start(self) -> np.ndarray:
        return self.loops[0].start

    @property
    def bbox(self) -> np.ndarray:
        return _bbox_of(self.loops)

    @property
    def bbox_size(self) -> float:
        """Half-width of the smallest square centred on the start point that holds the profile."""
        bbox_min, bbox_max = self.bbox
        return np.max(np.abs(np.concatenate([bbox_max - self.start, bbox_min - self.start])))

    def transformed(self, translate, scale) -> Profile:
        return Profile(tuple(loop.transformed(translate, scale) for loop in self.loops))

    def normalized(self) -> Profile:
        """Onto the 256 canvas: start point at (128, 128), bounding square half-width 95."""
        size = self.bbox_size
        if not size > 0:
            raise EmptyProgram(f"profile has zero size (bounding square half-width {size})")
        scale = Q.CANVAS_HALF_EXTENT / size
        return self.transformed(-self.start, scale).transformed(Q.CANVAS_CENTER, 1)

    def quantized(self) -> Profile:
        return Profile(tuple(loop.quantized() for loop in self.loops))

    def to_vector(self, where: str = "") -> np.ndarray:
        """(n_rows, 17): each loop as SOL + curves; raises LimitExceeded like DeepCAD returns None."""
        if len(self.loops) > MAX_N_LOOPS:
            raise LimitExceeded("MAX_N_LOOPS", len(self.loops), MAX_N_LOOPS, f"{where} (loops in a profile)")
        loop_vectors = [loop.to_vector() for loop in self.loops]
        for j, rows in enumerate(loop_vectors):
            if len(rows) > MAX_N_CURVES:
                raise LimitExceeded("MAX_N_CURVES", len(rows), MAX_N_CURVES,
                                    f"{where}, loop {j} (rows of SOL + curves)")
        return np.concatenate(loop_vectors, axis=0)

    def to_geometry(self, sketch_size: float) -> list[list[CurveGeom]]:
        """Canvas -> local coordinates relative to the start point (DeepCAD's ``denormalize``)."""
        scale = sketch_size / Q.CANVAS_HALF_EXTENT
        return [loop.to_geometry(-Q.CANVAS_CENTER, scale) for loop in self.loops]
