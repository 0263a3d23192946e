"""The distribution of synthetic programs (:class:`SynthConfig`), its named presets and the names it
chooses from (booleans, extent types, sketch planes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from cadrecon.cad.constants import (
    CUT,
    INTERSECT,
    JOIN,
    MAX_N_CURVES,
    MAX_N_EXT,
    MAX_N_LOOPS,
    NEW_BODY,
    ONE_SIDE,
    SYMMETRIC,
    TWO_SIDES,
)
from cadrecon.cad.errors import CadError
from cadrecon.cad.synth.outlines import OUTLINES

BOOLEAN_CODES = {"new_body": NEW_BODY, "join": JOIN, "cut": CUT, "intersect": INTERSECT}
EXTENT_CODES = {"one_side": ONE_SIDE, "symmetric": SYMMETRIC, "two_sides": TWO_SIDES}

# JSON-style sketch frames (normal, x axis) of the axis-aligned planes, named as Onshape's
# standard planes and their opposites. "left" (normal -x) is decoded by DeepCAD's arctan as +x
# with the x axis flipped; "bottom" (normal -z) has theta = pi, clipped to code 255: its plane
# comes back tilted by 1.4 degrees and the design treats it like a rotated one.
AXIS_FRAMES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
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
def _weights(**weights: float) -> Callable[[], dict[str, float]]:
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

    n_extrusions: tuple[int, int] = (1, 6)
    holes: tuple[int, int] = (0, 4)
    max_curves_per_loop: int = 12
    outer_shapes: dict[str, float] = field(default_factory=_weights(
        rectangle=0.24, circle=0.16, rounded_rectangle=0.08, slot=0.06, polygon=0.06, l_shape=0.09, t_shape=0.04,
        u_shape=0.05, plus=0.02, chamfered_rectangle=0.04, arch=0.05, gable=0.04, trapezoid=0.04, half_disc=0.03))
    feature_shapes: dict[str, float] = field(default_factory=_weights(
        circle=0.5, rectangle=0.18, rounded_rectangle=0.1, slot=0.1, polygon=0.08, chamfered_rectangle=0.04))
    fillet_prob: float = 0.25
    booleans: dict[str, float] = field(default_factory=_weights(join=0.42, cut=0.4, intersect=0.08, new_body=0.1))
    extents: dict[str, float] = field(default_factory=_weights(one_side=0.8, symmetric=0.13, two_sides=0.07))
    planes: dict[str, float] = field(default_factory=_weights(
        top=0.38, front=0.18, right=0.12, left=0.07, back=0.05, bottom=0.05, rotated=0.15))
    aspect: tuple[float, float] = (0.3, 1.0)
    thickness: tuple[float, float] = (0.06, 1.4)
    feature_scale: tuple[float, float] = (0.3, 0.8)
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
    def preset(name: str) -> SynthConfig:
        """A named configuration (``PRESETS``)."""
        if name not in PRESETS:
            raise ValueError(f"unknown synth preset {name!r}; known: {', '.join(PRESETS)}")
        return PRESETS[name]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)



PRESETS: dict[str, SynthConfig] = {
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
