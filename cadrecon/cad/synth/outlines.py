"""Outline families: the closed curves a base body or a feature is sketched with, each filling a box."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from cadrecon.cad.curves import cross2
from cadrecon.cad.synth.geometry import TICK, Box, Shape2D, _arc, _box_sides, _circle, _line, _rounded_polygon

if TYPE_CHECKING:  # config validates its outline names against OUTLINES: it imports this module
    from cadrecon.cad.synth.config import SynthConfig


class Outlines:
    """Outline families: each fills a box (touching all four of its sides, except polygon and
    circle in a non-square box) and returns a Shape2D without holes, or None if the box does not
    suit it. ``fillet`` is the radius of the rounded convex corners (0: sharp); ``cfg`` holds the
    proportions each family draws from."""

    @staticmethod
    def rectangle(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        r = min(fillet, min(box.width, box.height) / 2 - TICK) if fillet > 0 else 0.0
        loop = _rounded_polygon(box.corners(), [r] * 4)
        spans = {(1, -1): (box.u0 + r, box.u1 - r), (1, 1): (box.u0 + r, box.u1 - r),
                 (0, -1): (box.v0 + r, box.v1 - r), (0, 1): (box.v0 + r, box.v1 - r)}
        support = box.shrunk(r) if r > 0 else box
        return Shape2D([loop], box, [support], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def rounded_rectangle(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        radius = max(fillet, min(box.width, box.height) * float(rng.choice(cfg.rounded_corner_ratios)))
        return Outlines.rectangle(box, radius, rng, cfg)

    @staticmethod
    def chamfered_rectangle(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        c = min(box.width, box.height) * float(rng.choice(cfg.chamfer_ratios))
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        loop = _rounded_polygon([(u0 + c, v0), (u1 - c, v0), (u1, v0 + c), (u1, v1 - c), (u1 - c, v1), (u0 + c, v1),
                                 (u0, v1 - c), (u0, v0 + c)], [0] * 8)
        spans = {(1, -1): (u0 + c, u1 - c), (1, 1): (u0 + c, u1 - c),
                 (0, -1): (v0 + c, v1 - c), (0, 1): (v0 + c, v1 - c)}
        return Shape2D([loop], box, [box.shrunk(c / 2)], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def slot(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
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
    def circle(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        r = min(box.width, box.height) / 2
        center = box.center
        half = r / math.sqrt(2)
        return Shape2D([[_circle(center, r)]], Box.around(center, 2 * r, 2 * r),
                       [Box.around(center, 2 * half, 2 * half)], [])

    @staticmethod
    def polygon(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        """A regular polygon (3, 5, 6 or 8 sides) in the box's incircle; even ones have a vertex on
        +u, odd ones on +v, so the polygon reaches the box there."""
        n = int(rng.choice(list(cfg.polygon_sides), p=list(cfg.polygon_sides.values())))
        r = min(box.width, box.height) / 2
        center = box.center
        start = 0.0 if n % 2 == 0 else math.pi / 2
        angles = [start + 2 * math.pi * k / n for k in range(n)]
        vertices = [center + r * np.array([math.cos(angle), math.sin(angle)]) for angle in angles]
        side = 2 * r * math.sin(math.pi / n)
        radius = min(fillet, side / (2 * math.tan(math.pi / n)) * cfg.polygon_max_fillet) if fillet > 0 else 0.0
        loop = _rounded_polygon(vertices, [radius] * n)
        half = r * math.cos(math.pi / n) / math.sqrt(2) - radius
        points = np.array(vertices)
        outline = Box(*points.min(axis=0), *points.max(axis=0))
        return Shape2D([loop], outline, [Box.around(center, 2 * half, 2 * half)] if half > 0 else [], [])

    @staticmethod
    def _rectilinear(box: Box, vertices: list[tuple[float, float]], arms: list[Box], fillet: float,
                     rng: np.random.Generator) -> Shape2D | None:
        """A polygon of axis-parallel edges, mirrored at random, with convex corners rounded."""
        flip_u, flip_v = bool(rng.integers(2)), bool(rng.integers(2))

        def mirror(u: float, v: float) -> tuple[float, float]:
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
        spans: dict[tuple[int, int], tuple[float, float]] = {}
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
    def _arm(box: Box, rng: np.random.Generator, cfg: SynthConfig) -> tuple[float, float]:
        ratios = cfg.arm_ratios
        return float(rng.choice(ratios)) * box.width, float(rng.choice(ratios)) * box.height

    @staticmethod
    def l_shape(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = Outlines._arm(box, rng, cfg)
        vertices = [(u0, v0), (u1, v0), (u1, v0 + a), (u0 + b, v0 + a), (u0 + b, v1), (u0, v1)]
        arms = [Box(u0, v0, u1, v0 + a), Box(u0, v0 + a, u0 + b, v1)]
        return Outlines._rectilinear(box, vertices, arms, fillet, rng)

    @staticmethod
    def t_shape(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = Outlines._arm(box, rng, cfg)
        uc = (u0 + u1) / 2
        vertices = [(uc - b / 2, v0), (uc + b / 2, v0), (uc + b / 2, v1 - a), (u1, v1 - a), (u1, v1), (u0, v1),
                    (u0, v1 - a), (uc - b / 2, v1 - a)]
        arms = [Box(u0, v1 - a, u1, v1), Box(uc - b / 2, v0, uc + b / 2, v1 - a)]
        return Outlines._rectilinear(box, vertices, arms, fillet, rng)

    @staticmethod
    def u_shape(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = Outlines._arm(box, rng, cfg)
        b = min(b, box.width * cfg.u_max_arm)
        vertices = [(u0, v0), (u1, v0), (u1, v1), (u1 - b, v1), (u1 - b, v0 + a), (u0 + b, v0 + a), (u0 + b, v1),
                    (u0, v1)]
        arms = [Box(u0, v0, u1, v0 + a), Box(u0, v0 + a, u0 + b, v1), Box(u1 - b, v0 + a, u1, v1)]
        return Outlines._rectilinear(box, vertices, arms, fillet, rng)

    @staticmethod
    def plus(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        b, a = Outlines._arm(box, rng, cfg)
        uc, vc = box.center
        vertices = [(uc - b / 2, v0), (uc + b / 2, v0), (uc + b / 2, vc - a / 2), (u1, vc - a / 2), (u1, vc + a / 2),
                    (uc + b / 2, vc + a / 2), (uc + b / 2, v1), (uc - b / 2, v1), (uc - b / 2, vc + a / 2),
                    (u0, vc + a / 2), (u0, vc - a / 2), (uc - b / 2, vc - a / 2)]
        arms = [Box(u0, vc - a / 2, u1, vc + a / 2), Box(uc - b / 2, v0, uc + b / 2, vc - a / 2),
                Box(uc - b / 2, vc + a / 2, uc + b / 2, v1)]
        return Outlines._rectilinear(box, vertices, arms, 0.0, rng)

    @staticmethod
    def arch(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        """A rectangle ending in a half circle on its +v side (a tombstone)."""
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        r = box.width / 2
        if box.height < r + 4 * TICK:
            return None
        uc = (u0 + u1) / 2
        loop = [_line((u0, v0), (u1, v0)), _line((u1, v0), (u1, v1 - r)),
                _arc((u1, v1 - r), (u0, v1 - r), (uc, v1 - r), True),
                _line((u0, v1 - r), (u0, v0))]
        spans = {(1, -1): (u0, u1), (0, -1): (v0, v1 - r), (0, 1): (v0, v1 - r)}
        return Shape2D([loop], box, [Box(u0, v0, u1, v1 - r)], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def gable(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        """A rectangle with a triangular roof on its +v side."""
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        eave = v1 - box.height * float(rng.choice(cfg.gable_roof_ratios))
        loop = _rounded_polygon([(u0, v0), (u1, v0), (u1, eave), ((u0 + u1) / 2, v1), (u0, eave)], [0] * 5)
        spans = {(1, -1): (u0, u1), (0, -1): (v0, eave), (0, 1): (v0, eave)}
        return Shape2D([loop], box, [Box(u0, v0, u1, eave)], _box_sides(box, spans, (box.width, box.height)))

    @staticmethod
    def trapezoid(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        u0, v0, u1, v1 = box.u0, box.v0, box.u1, box.v1
        inset = box.width * float(rng.choice(cfg.trapezoid_inset_ratios))
        loop = _rounded_polygon([(u0, v0), (u1, v0), (u1 - inset, v1), (u0 + inset, v1)], [0] * 4)
        return Shape2D([loop], box, [Box(u0 + inset, v0, u1 - inset, v1)],
                       _box_sides(box, {(1, -1): (u0, u1)}, (box.width, box.height)))

    @staticmethod
    def half_disc(box: Box, fillet: float, rng: np.random.Generator, cfg: SynthConfig) -> Shape2D | None:
        """A half circle standing on its diameter (the box's -v side)."""
        r = min(box.width / 2, box.height)
        uc = (box.u0 + box.u1) / 2
        loop = [_line((uc - r, box.v0), (uc + r, box.v0)), _arc((uc + r, box.v0), (uc - r, box.v0), (uc, box.v0), True)]
        outline = Box(uc - r, box.v0, uc + r, box.v0 + r)
        half = r / math.sqrt(2)
        return Shape2D([loop], outline, [Box(uc - half, box.v0, uc + half, box.v0 + half)],
                       _box_sides(outline, {(1, -1): (uc - r, uc + r)}, (outline.width, outline.height)))


OUTLINES: dict[str, Callable[[Box, float, np.random.Generator, SynthConfig], Shape2D | None]] = {
    name: getattr(Outlines, name) for name in (
        "rectangle", "rounded_rectangle", "chamfered_rectangle", "slot", "circle", "polygon", "l_shape", "t_shape",
        "u_shape", "plus", "arch", "gable", "trapezoid", "half_disc")}
