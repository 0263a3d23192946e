"""The designer: a base body with holes, then features placed on its faces (bosses, holes, pockets,
notches, extensions, trims) until the drawn count is reached or nothing fits."""

from __future__ import annotations

import math

import numpy as np

from cadrecon.cad.constants import (
    CUT,
    INTERSECT,
    JOIN,
    MAX_N_EXT,
    MAX_TOTAL_LEN,
    NEW_BODY,
    ONE_SIDE,
    SYMMETRIC,
    TWO_SIDES,
)
from cadrecon.cad.curves import Arc
from cadrecon.cad.synth.config import AXIS_FRAMES, BOOLEAN_CODES, ProgramRejected
from cadrecon.cad.synth.frames import Frame, _random_frame
from cadrecon.cad.synth.geometry import (
    HALF_CUBE,
    MAX_EXTENT,
    TICK,
    Box,
    Shape2D,
    _arc,
    _choice,
    _circle,
    _inside,
    _is_rectangle,
    _line,
    _map_shape,
    _rounded_polygon,
)
from cadrecon.cad.synth.layout import Face, Layout, Step
from cadrecon.cad.synth.outlines import OUTLINES


class Designer(Layout):
    """Draws one design: the base body, then features until the target count is reached or no
    feature fits (see :mod:`cadrecon.cad.synth`)."""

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
        with_center = count == 1 or (count >= 3 and self.rng.random() < self.cfg.ring_center_prob)
        ring = count - int(with_center)  # a bolt circle of 2 or more holes
        central_r = 0.0
        if with_center:
            scale = self.cfg.ring_center_scale if ring else self.uniform(self.cfg.center_hole_scale)
            central_r = self.snap(reach * scale)
            if central_r >= reach - self.clear:
                return shape
            loops.append([_circle(center, central_r)])
        supports: list[Box] = []
        if ring >= 2:
            hole_r = self.snap(reach * self.uniform(self.cfg.bolt_hole_scale))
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
        squat = self.cfg.corner_holes_min_aspect
        corners = count >= 4 and inner.width > squat * inner.height and inner.height > squat * inner.width
        if corners:
            r = self.snap(short * self.uniform(self.cfg.corner_hole_scale))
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
        r = self.snap(short / 2 * self.uniform(self.cfg.row_hole_scale))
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
        if self.rng.random() < self.cfg.base_turn_prob:  # another in-plane x axis (gamma code) than the standard one
            turned = in_plane[int(self.rng.integers(2))] * float(self.rng.choice([-1.0, 1.0]))
            if not self.cfg.canonical:  # drawn all the same, so a canonical stream keeps the plain one's designs
                x_axis = turned
        return Frame.encode(normal, x_axis)

    def draw_base(self) -> None:
        """The first extrusion: a footprint in the base plane, extruded so that the body reaches
        the normalization cube's boundary exactly on its dominant axis."""
        rng = self.rng
        self.base = self.draw_base_frame()
        aspect = self.uniform(self.cfg.aspect)
        height = math.exp(self.uniform(tuple(math.log(t) for t in self.cfg.thickness)))  # log-uniform: plates
        extent_type = self.extent_type()
        placements = tuple(self.cfg.base_placements)
        placement = placements[int(rng.choice(len(placements), p=list(self.cfg.base_placements.values())))]
        # Relative footprint (major side 1) and the span it reaches from the origin.
        major, minor = 1.0, aspect
        reach_major = major / 2 if placement == "centered" else major
        reach_minor = minor if placement == "corner" else minor / 2
        if extent_type == ONE_SIDE:
            reach_w = height
        elif extent_type == SYMMETRIC:
            reach_w = height / 2
        else:
            split = float(rng.choice(self.cfg.two_sides_splits))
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
            sign = -1.0 if rng.random() < self.cfg.base_flip_prob and not self.cfg.canonical else 1.0
            e1, e2, w_lo, w_hi = sign * w_reach, 0.0, min(0.0, sign * w_reach), max(0.0, sign * w_reach)
        elif extent_type == SYMMETRIC:
            e1, e2, w_lo, w_hi = w_reach, 0.0, -w_reach, w_reach
        else:
            other = self.snap(w_reach * (1 - split) / split)
            e1, e2 = (w_reach, other) if rng.random() < 0.5 else (other, w_reach)
            w_lo, w_hi = -e2, e1
        # The footprint box, the major side along u or v.
        along_u = rng.random() < self.cfg.base_along_u_prob
        sizes = (major_len, minor_len) if along_u else (minor_len, major_len)
        lows = []
        for k, size in enumerate(sizes):
            is_major = (k == 0) == along_u
            if placement == "centered" or (placement == "centered_edge" and is_major):
                lows.append(-self.tick(size / 2) if not is_major else -size / 2)
            else:
                lows.append(0.0 if rng.random() < self.cfg.base_from_origin_prob else -size)
        box = Box(lows[0], lows[1], lows[0] + sizes[0], lows[1] + sizes[1])
        name, shape = self.outline(self.cfg.outer_shapes, box)
        holes = int(rng.integers(self.cfg.holes[0], self.cfg.holes[1] + 1))
        shape = self.add_holes(shape, name, holes)
        step = Step(self.base, np.zeros(3), shape, NEW_BODY, extent_type, e1, e2, "base")
        if not self.add(step):
            raise ProgramRejected("the base body does not fit")
        thickness = w_hi - w_lo
        exact = self.base.exact
        bounds = shape.outline if _is_rectangle(shape.loops[0]) else None
        for support in shape.supports:
            group = self.group()
            for sign, level in ((1, w_hi), (-1, w_lo)):
                self.faces.append(Face(2, sign, level, support, thickness, thickness, exact, group, bounds))
        if exact:  # side faces take perpendicular sketch planes, exact only on an exact base
            for side in shape.sides:
                through = shape.outline.width if side.axis == 0 else shape.outline.height
                face = Face(side.axis, side.sign, side.level, Box(side.lo, w_lo, side.hi, w_hi), side.depth,
                             through, False, self.group())
                self.faces.append(face)
                self.base_sides.append(face)
        self.base_shape = shape
        self.base_name = name
        self.base_span = (w_lo, w_hi)
        self.base_box = (self.lo.copy(), self.hi.copy())

    def boss(self, face: Face, operation: int) -> bool:
        """A join standing on ``face``: a feature outline (sometimes a tube) extruded outward."""
        info, region = self.region_on(face)
        if region is None:
            return False
        shape = self.feature_outline(region)
        if shape is None:
            return False
        if self.rng.random() < self.cfg.tube_prob and self.cfg.holes[1] > 0 and shape.supports:
            inner = shape.supports[0].shrunk(self.clear)
            if inner is not None and min(inner.width, inner.height) > 4 * TICK:
                hole = self.feature_outline(inner, scale=self.uniform(self.cfg.tube_hole_scale), center=inner.center)
                if hole is not None:
                    shape = Shape2D(shape.loops + [hole.loops[0]], shape.outline, [], shape.sides)
        room = HALF_CUBE - face.sign * face.level
        size = max(shape.outline.width, shape.outline.height)
        height = self.snap(size * self.uniform(self.cfg.boss_height), minimum=2)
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
            self.faces.append(Face(face.axis, face.sign, face.level + face.sign * height, support.mapped(inverse),
                                    height + face.depth, height + face.through, face.exact, face.group, bounds))
        return True

    def cut(self, face: Face, through: bool) -> bool:
        """A through hole (or hole pattern) or a blind pocket into ``face``."""
        info, region = self.region_on(face)
        if region is None:
            return False
        slack = self.slack(face.exact)
        if through:
            depth = face.through + self.clear
        else:
            depth = self.snap(face.depth * self.uniform(self.cfg.pocket_depth))
            if depth > face.depth - self.clear:
                return False
        plan = self.cut_spec(depth, slack, self.extent_type())
        if plan is None:
            return False
        extent_type, spec = plan[0], plan[1:]
        shapes = []
        room = self.target - len(self.steps)  # steps left to the drawn count
        if through and room >= 2 and self.rng.random() < self.cfg.hole_pattern_prob:
            # A pattern of equal holes, one cut each (one profile per extrusion, as DeepCAD has them).
            count = int(self.rng.integers(2, min(room, 4) + 1))
            r = self.snap(min(region.width, region.height) * self.uniform(self.cfg.pattern_hole_scale), minimum=1)
            inner = region.shrunk(r)
            if inner is None:
                return False
            points = inner.corners() if count == 4 else [
                inner.center
                + (np.array([inner.width, 0]) if inner.width >= inner.height else np.array([0, inner.height]))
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
                self.faces.append(Face(face.axis, face.sign, face.level - face.sign * depth, floor,
                                        face.depth - depth, face.through - depth, face.exact, face.group))
        return True

    def notch(self, face: Face) -> bool:
        """A rectangular cut across one edge (or across the whole face) of a rectangular face."""
        if face.bounds is None:
            return False
        info = self.placement(face.axis, face.level)
        bounds, over = face.bounds, self.clear
        along_u = self.rng.random() < 0.5
        length = bounds.width if along_u else bounds.height
        across = bounds.height if along_u else bounds.width
        width = self.snap(across * self.uniform(self.cfg.notch_width), minimum=2)
        if self.rng.random() < self.cfg.groove_prob:  # a groove across the whole face
            start, end = -over, length + over
        else:  # a notch into one edge
            deep = self.snap(length * self.uniform(self.cfg.notch_length), minimum=2)
            start, end = (length - deep, length + over) if self.rng.random() < 0.5 else (-over, deep)
        middle = self.tick(across / 2 + (self.rng.random() - 0.5) * (across - width - 2 * self.clear))
        lo = (bounds.u0, bounds.v0)
        if along_u:
            box = Box(lo[0] + start, lo[1] + middle - width / 2, lo[0] + end, lo[1] + middle + width / 2)
        else:
            box = Box(lo[0] + middle - width / 2, lo[1] + start, lo[0] + middle + width / 2, lo[1] + end)
        shape = OUTLINES["rectangle"](box.mapped(info[2]), 0.0, self.rng, self.cfg)
        depth = self.snap(face.depth * self.uniform(self.cfg.notch_depth))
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
        length = min(self.snap(self.uniform(self.cfg.extension_length) * HALF_CUBE), self.snap(room, minimum=0))
        if length < 2 * self.cfg.snap * TICK:
            return False
        lo, hi = side.region.u0, side.region.u1  # along the side
        span = hi - lo
        if self.rng.random() < self.cfg.extension_full_side_prob:
            a, b = lo, hi
        else:
            part = self.snap(span * self.uniform(self.cfg.extension_part), minimum=2)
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
        shape = OUTLINES["rectangle"](box, 0.0, self.rng, self.cfg)
        w_lo, w_hi = self.base_span
        base_height = w_hi - w_lo
        height = self.snap(base_height * float(self.rng.choice(self.cfg.extension_heights)), minimum=2)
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
        step = Step(self.base, np.zeros(3), shape, operation, *extent, "extension")
        if not self.add(step):
            return False
        self.faces.remove(side)
        # The part beyond the base's side carries the extension's own faces.
        outer = Box(min(side.level + sign * overlap, far), a, max(side.level + sign * overlap, far), b) if axis == 0 \
            else Box(a, min(side.level + sign * overlap, far), b, max(side.level + sign * overlap, far))
        height_w = span_w[1] - span_w[0]
        group = self.group()
        for face_sign, level in ((1, span_w[1]), (-1, span_w[0])):
            self.faces.append(Face(2, face_sign, level, outer, height_w, height_w, self.base.exact, group, outer))
        self.faces.append(Face(axis, sign, far, Box(a, span_w[0], b, span_w[1]), length, length + (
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
        radius = self.tick(reach + (diagonal - reach) * self.uniform(self.cfg.round_trim_reach))
        shape = Shape2D([[_circle(center, radius)]], Box.around(center, 2 * radius, 2 * radius), [], [])
        margin = self.clear
        extent_type = self.extent_type()
        middle = self.tick((lo[2] + hi[2]) / 2)
        if extent_type == SYMMETRIC or hi[2] - lo[2] + 2 * margin > MAX_EXTENT:
            origin, extent = middle, (SYMMETRIC, max(hi[2] - middle, middle - lo[2]) + margin, 0.0)
        else:
            origin, extent = lo[2] - margin, (ONE_SIDE, hi[2] - lo[2] + 2 * margin, 0.0)
        step = Step(self.base, np.array([0.0, 0.0, origin]), shape, INTERSECT, *extent, "round trim")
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
        top = self.rng.random() < self.cfg.profile_trim_top_prob
        kind = self.rng.choice(list(self.cfg.profile_trims), p=list(self.cfg.profile_trims.values()))
        size = self.snap(min(body.width, body.height) * self.uniform(self.cfg.profile_trim_size), minimum=2)
        if kind == "arch":
            rise = self.snap(body.height * self.uniform(self.cfg.arch_rise), minimum=2)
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
        step = Step(frame, origin, shape, INTERSECT, *extent, "profile trim")
        if not self.add(step):
            return False
        self.faces = [f for f in self.faces if f.axis == 2 and f.sign == (-1 if top else 1)]
        return True

    # --------------------------------------------------------------------------- drive
    def draw(self) -> list[Step]:
        self.draw_base()
        self.target = int(self.rng.integers(self.cfg.n_extrusions[0], self.cfg.n_extrusions[1] + 1))
        tries = 0
        while len(self.steps) < self.target and tries < self.cfg.feature_tries:
            tries += 1
            operation = BOOLEAN_CODES[_choice(self.rng, self.cfg.booleans)]
            if operation in (JOIN, NEW_BODY):
                use_extension = self.base_sides and self.rng.random() < self.cfg.extension_prob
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
                kind = self.rng.choice(list(self.cfg.cuts), p=list(self.cfg.cuts.values()))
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
