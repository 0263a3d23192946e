"""The state of a design being drawn (its steps, the faces where features may stand, its row budget) and
the placement of sketch planes and extents on those faces."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cadrecon.cad.constants import (
    INTERSECT,
    JOIN,
    MAX_N_EXT,
    MAX_TOTAL_LEN,
    NEW_BODY,
    ONE_SIDE,
    SYMMETRIC,
    TWO_SIDES,
)
from cadrecon.cad.synth.config import EXTENT_CODES, ProgramRejected, SynthConfig
from cadrecon.cad.synth.frames import Frame
from cadrecon.cad.synth.geometry import HALF_CUBE, MAX_EXTENT, TICK, Box, Shape2D, _choice, _loop_box
from cadrecon.cad.synth.outlines import OUTLINES


@dataclass
class Step:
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

    def interval(self) -> tuple[float, float]:
        """The prism's span along the sketch normal."""
        if self.extent_type == SYMMETRIC:
            return -abs(self.extent_one), abs(self.extent_one)
        if self.extent_type == TWO_SIDES:
            ends = (0.0, self.extent_one, -self.extent_two)
            return min(ends), max(ends)
        return min(0.0, self.extent_one), max(0.0, self.extent_one)


@dataclass
class Face:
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
    bounds: Box | None = None


_IN_PLANE = {0: (1, 2), 1: (0, 2), 2: (0, 1)}


class Layout:
    """A design being drawn: its steps and row budget, the faces where a feature may stand and
    how sketch planes and extents are placed on them. :class:`Designer` adds the features."""

    def __init__(self, rng: np.random.Generator, config: SynthConfig) -> None:
        self.rng = rng
        self.cfg = config
        self.steps: list[Step] = []
        self.faces: list[Face] = []
        self.base_sides: list[Face] = []  # sides of the base outline (extensions attach there)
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

    def uniform(self, bounds: tuple[float, float]) -> float:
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

    def add(self, step: Step) -> bool:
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

    def local_box(self, step: Step) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box of a step's prism in base-frame local coordinates. Sketch planes are parallel
        or (exact bases only) perpendicular to the base, so the map is a signed permutation."""
        outline = _loop_box(step.shape.loops[0])
        a, b = step.interval()
        rotation = step.frame.local_axes() @ self.base.local_axes().T  # rows: sketch axes in local coordinates
        corners = np.array([[u, v, t] for u in (outline.u0, outline.u1) for v in (outline.v0, outline.v1)
                            for t in (a, b)])
        points = step.origin + corners @ rotation
        return points.min(axis=0), points.max(axis=0)

    # ----------------------------------------------------------------------- outlines
    def outline(self, weights: dict[str, float], box: Box) -> tuple[str, Shape2D]:
        """A base outline filling ``box``: (name, shape). An outline that does not suit the box, or
        has too many curves once its corners are rounded, is drawn again (then without fillets)."""
        for attempt in range(self.cfg.outline_draws):
            name = _choice(self.rng, weights)
            fillet = 0.0
            if attempt < self.cfg.outline_fillet_draws and self.rng.random() < self.cfg.fillet_prob:
                fillet = self.snap(min(box.width, box.height) * float(self.rng.choice(self.cfg.outline_fillet_ratios)))
            shape = OUTLINES[name](box, fillet, self.rng, self.cfg)
            if shape is not None and len(shape.loops[0]) <= self.cfg.max_curves_per_loop:
                return name, shape
        raise ProgramRejected(f"no outline of {sorted(weights)} suits a {box.width:.3f} x {box.height:.3f} footprint")

    def feature_outline(self, region: Box, scale: float | None = None,
                        center: np.ndarray | None = None) -> Shape2D | None:
        """A feature's outline inside ``region``: its size a fraction of the region, snapped; centred
        on ``center``, else on the region's centre or (40%) somewhere else inside it."""
        scale = self.uniform(self.cfg.feature_scale) if scale is None else scale
        name = _choice(self.rng, self.cfg.feature_shapes)
        if name in ("circle", "polygon"):
            side = self.snap(scale * min(region.width, region.height), minimum=2)
            width = height = side
        else:
            width = self.snap(scale * region.width, minimum=2)
            ratio = float(self.rng.choice(self.cfg.feature_height_ratios))
            height = self.snap(scale * region.height * ratio, minimum=2)
        width, height = min(width, region.width), min(height, region.height)
        if min(width, height) < 2 * self.cfg.snap * TICK:
            return None
        if center is None:
            free = np.array([region.width - width, region.height - height])
            offset = 0.0 if self.rng.random() < self.cfg.feature_centered_prob else (self.rng.random(2) - 0.5) * free
            center = region.center + offset
        center = np.array([self.tick(c) for c in center])
        box = Box.around(center, width, height)
        box = Box(max(box.u0, region.u0), max(box.v0, region.v0), min(box.u1, region.u1), min(box.v1, region.v1))
        rounded = self.rng.random() < self.cfg.fillet_prob
        fillet = self.snap(min(width, height) * self.cfg.feature_fillet_ratio) if rounded else 0.0
        shape = OUTLINES[name](box, fillet, self.rng, self.cfg)
        if shape is None or len(shape.loops[0]) > self.cfg.max_curves_per_loop:
            return None
        return shape

    # -------------------------------------------------------------------------- holes
    # ----------------------------------------------------------------------- placement
    def placement(self, axis: int, level: float) -> tuple[Frame, np.ndarray, np.ndarray]:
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

    def extents(self, frame: Frame, axis: int, sign: int, outward: tuple[float, float],
                extent_type: int) -> tuple[int, float, float] | None:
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

    def cut_spec(self, depth: float, slack: float, extent_type: int) -> tuple[int, float, tuple[float, float]] | None:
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

    def step_on(self, face: Face, shape: Shape2D, operation: int, offset: float, outward: tuple[float, float],
                extent_type: int, feature: str, frame_info=None) -> Step | None:
        """A step sketched on a plane ``offset`` outward of ``face`` (shape in sketch coordinates)."""
        frame, origin, _ = frame_info or self.placement(face.axis, face.level)
        origin = origin.copy()
        origin[face.axis] = face.level + face.sign * offset
        extents = self.extents(frame, face.axis, face.sign, outward, extent_type)
        if extents is None:
            return None
        return Step(frame, origin, shape, operation, extents[0], extents[1], extents[2], feature)

    def region_on(self, face: Face) -> tuple[tuple[Frame, np.ndarray, np.ndarray], Box | None]:
        info = self.placement(face.axis, face.level)
        region = face.region.shrunk(self.clear)
        return info, (region.mapped(info[2]) if region is not None else None)

    # ------------------------------------------------------------------------- features
