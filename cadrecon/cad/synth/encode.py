"""A design -> its (N, 17) vector, through the representation's own json2vec path."""

from __future__ import annotations

import math

import numpy as np

from cadrecon.cad.constants import (
    CUT,
    INTERSECT,
)
from cadrecon.cad.curves import Circle, Curve, Line, cross2
from cadrecon.cad.extrude import Extrude
from cadrecon.cad.sequence import CADSequence
from cadrecon.cad.sketch import Loop, Profile
from cadrecon.cad.synth.config import ProgramRejected
from cadrecon.cad.synth.frames import Frame
from cadrecon.cad.synth.geometry import HALF_CUBE
from cadrecon.cad.synth.layout import Step


def _curve_span(curve: Curve, direction: np.ndarray) -> tuple[float, float]:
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


def _world_box(steps: list[Step], base: Frame, offset: np.ndarray) -> np.ndarray:
    """(2, 3) [min, max] corner of the union of the joined prisms, cut down by the intersected
    ones (cuts are assumed not to remove a whole extreme; the check verifies the built solid)."""
    to_world = base.local_axes().T  # local (u, v, w) -> world
    box: np.ndarray | None = None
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


def _extrude(step: Step, base: Frame, offset: np.ndarray) -> Extrude:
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


def encode_design(steps: list[Step], base: Frame) -> np.ndarray:
    """Design -> (N, 17) vector through the representation's own json2vec path."""
    box = _world_box(steps, base, np.zeros(3))
    offset = _fit_offset(box, base) if base.exact else np.zeros(3)
    box = box + offset
    extrudes = tuple(_extrude(step, base, offset) for step in steps)
    sequence = CADSequence(extrudes, np.array([box[1], box[0]]))  # DeepCAD's bbox: [max_point, min_point]
    return sequence.normalized().quantized().to_vector()
