"""The distribution of synthetic programs (:class:`SynthConfig`), its named presets and the names it
chooses from (booleans, extent types, sketch planes)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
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
        canonical: one encoding per solid: the base is sketched in its plane's standard frame
            (never turned) and a one-sided base extruded along its normal (never flipped), so
            no solid appears under several programs (with ``base_turn_prob`` the top-plane base
            appears with gamma codes 128, 192, 64 and 255 for one solid, and a decoder that
            predicts each argument on its own averages the modes). The draws are still made,
            so a canonical stream holds the plain one's designs, each in its standard frame.

    The fields after ``max_attempts`` tune how the designer draws each part of a program, one
    comment each. ``*_ratios``, ``*_splits`` and ``*_heights`` are picked from uniformly, a pair
    ``(low, high)`` is drawn uniformly from, a ``*_prob`` is the chance of the case it names, and
    a dict of probabilities (summing to 1) picks one of the names the designer knows.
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
    canonical: bool = False

    # Outline families (``OUTLINES``); sizes are fractions of the box an outline fills.
    rounded_corner_ratios: tuple[float, ...] = (0.15, 0.25, 0.35)  # a rounded rectangle's corner radius / short side
    chamfer_ratios: tuple[float, ...] = (0.15, 0.25)  # a chamfered rectangle's chamfer / short side
    polygon_sides: dict[int, float] = field(  # a regular polygon's number of sides
        default_factory=lambda: {3: 0.2, 5: 0.2, 6: 0.45, 8: 0.15})
    polygon_max_fillet: float = 0.45  # a polygon's corner radius at most this share of its inradius
    arm_ratios: tuple[float, ...] = (0.3, 0.4, 0.5)  # an L/T/U/plus arm's width / the box side across it
    u_max_arm: float = 0.35  # a U's side arms at most this share of its width (the gap stays open)
    gable_roof_ratios: tuple[float, ...] = (0.3, 0.45)  # a gable's roof height / its height
    trapezoid_inset_ratios: tuple[float, ...] = (0.15, 0.25)  # a trapezoid's top inset on each side / its width

    # Outlines as the designer draws them.
    outline_draws: int = 8  # base outlines drawn for a footprint before the program is rejected
    outline_fillet_draws: int = 4  # of these, the first ones may round corners (the others have fewer curves)
    outline_fillet_ratios: tuple[float, ...] = (0.1, 0.2, 0.3)  # a base outline's fillet radius / its short side
    feature_height_ratios: tuple[float, ...] = (0.5, 0.75, 1.0)  # a non-round feature's height / its scaled width
    feature_centered_prob: float = 0.6  # a feature centred on its region (else shifted inside it)
    feature_fillet_ratio: float = 0.2  # a feature's fillet radius / its short side

    # Holes of the base profile.
    ring_center_prob: float = 0.5  # with 3+ holes in a round outline, a central hole besides the bolt circle
    ring_center_scale: float = 0.3  # the central hole's radius / the incircle's, beside a bolt circle
    center_hole_scale: tuple[float, float] = (0.3, 0.8)  # the same for a central hole alone
    bolt_hole_scale: tuple[float, float] = (0.08, 0.16)  # a bolt circle hole's radius / the incircle's
    corner_holes_min_aspect: float = 0.3  # corner holes only where the box's sides differ less than this ratio
    corner_hole_scale: tuple[float, float] = (0.08, 0.18)  # a corner hole's radius / the box's short side
    row_hole_scale: tuple[float, float] = (0.3, 0.6)  # a row hole's radius / half the box's short side

    # The base body.
    base_turn_prob: float = 0.3  # an axis-aligned base sketched with another in-plane x axis than the standard one
    base_placements: dict[str, float] = field(  # where the footprint lies around the origin
        default_factory=_weights(centered=0.6, corner=0.25, centered_edge=0.15))
    two_sides_splits: tuple[float, ...] = (0.5, 0.65, 0.8)  # a two-sided base's share of height on its longer side
    base_flip_prob: float = 0.15  # a one-sided base extruded against its sketch normal
    base_along_u_prob: float = 0.6  # the footprint's major side along the sketch's u axis (else v)
    base_from_origin_prob: float = 0.75  # an off-centre footprint starting at the origin (else ending there)

    # Features (``Designer.draw``).
    feature_tries: int = 12  # feature draws per program before it ends short of its drawn count
    extension_prob: float = 0.35  # a join or new body that extends the base at a side (else a boss on a face)
    cuts: dict[str, float] = field(default_factory=_weights(hole=0.5, pocket=0.3, notch=0.2))  # the kind of a cut
    tube_prob: float = 0.25  # a boss with a hole through it (a tube), when the config allows holes
    tube_hole_scale: tuple[float, float] = (0.4, 0.8)  # a tube's hole / the boss's inner region
    boss_height: tuple[float, float] = (0.25, 1.5)  # a boss's height / its outline's major side
    pocket_depth: tuple[float, float] = (0.25, 0.7)  # a pocket's depth / the material behind its face
    hole_pattern_prob: float = 0.3  # a through hole drawn as a pattern of 2-4 equal holes (one cut each)
    pattern_hole_scale: tuple[float, float] = (0.08, 0.18)  # a pattern hole's radius / the region's short side
    notch_width: tuple[float, float] = (0.2, 0.45)  # a notch's width / the face's side across it
    groove_prob: float = 0.5  # a notch that crosses the whole face (a groove) instead of one edge
    notch_length: tuple[float, float] = (0.2, 0.4)  # an edge notch's length into the face / the face's side
    notch_depth: tuple[float, float] = (0.25, 0.6)  # a notch's depth / the material behind its face
    extension_length: tuple[float, float] = (0.15, 0.6)  # how far an extension reaches out / half the cube
    extension_full_side_prob: float = 0.5  # an extension as wide as the base side it attaches to
    extension_part: tuple[float, float] = (0.3, 0.7)  # else its width / that side's length
    extension_heights: tuple[float, ...] = (0.4, 0.6, 1.6, 2.5, 3.5)  # an extension's height / the base's height
    round_trim_reach: tuple[float, float] = (0.25, 0.7)  # a round trim's radius, from the sides (0) to the corners (1)
    profile_trim_top_prob: float = 0.7  # a profile trim that shapes the body's top (else its bottom)
    profile_trims: dict[str, float] = field(  # the side view a profile trim cuts
        default_factory=_weights(chamfer=0.4, round=0.4, arch=0.2))
    profile_trim_size: tuple[float, float] = (0.2, 0.45)  # a chamfer or round / the body's short side in the view
    arch_rise: tuple[float, float] = (0.15, 0.35)  # an arch's rise / the body's height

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
            raise ValueError(f"SynthConfig.max_curves_per_loop = {self.max_curves_per_loop}: "
                             f"need 4..{MAX_N_CURVES - 1}")
        for name, known in (("outer_shapes", OUTLINES), ("feature_shapes", OUTLINES), ("booleans", BOOLEAN_CODES),
                            ("extents", EXTENT_CODES), ("planes", PLANE_CHOICES)):
            weights = getattr(self, name)
            unknown = sorted(set(weights) - set(known))
            if unknown or any(w < 0 for w in weights.values()) or not sum(weights.values()) > 0:
                raise ValueError(f"SynthConfig.{name} = {weights}: weights must be >= 0, not all 0, with names "
                                 f"from {sorted(known)}" + (f" (unknown: {unknown})" if unknown else ""))
        if self.snap < 1 or self.clearance < 2 or self.max_attempts < 1:
            raise ValueError("SynthConfig: snap >= 1, clearance >= 2 and max_attempts >= 1 are required")
        self._check_tuning()

    def _check_tuning(self) -> None:
        """The designer's tuning fields: probabilities in [0, 1], ordered pairs of positive shares,
        picks from non-empty positive choices, probability dicts over the names the designer knows."""
        for name, known in (("base_placements", ("centered", "corner", "centered_edge")),
                            ("cuts", ("hole", "pocket", "notch")), ("profile_trims", ("chamfer", "round", "arch")),
                            ("polygon_sides", range(3, MAX_N_CURVES))):
            probabilities = getattr(self, name)
            unknown = sorted(set(probabilities) - set(known))
            if unknown or any(p < 0 for p in probabilities.values()) or \
                    abs(sum(probabilities.values()) - 1) > 1e-9:
                raise ValueError(f"SynthConfig.{name} = {probabilities}: probabilities >= 0 summing to 1, with names "
                                 f"from {list(known)}" + (f" (unknown: {unknown})" if unknown else ""))
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name.endswith("_prob") and not 0 <= value <= 1:
                raise ValueError(f"SynthConfig.{item.name} = {value}: need a probability")
            if item.type == "tuple[float, float]" and not 0 < value[0] <= value[1]:
                raise ValueError(f"SynthConfig.{item.name} = {value}: need 0 < low <= high")
            if item.type == "tuple[float, ...]" and not (value and all(v > 0 for v in value)):
                raise ValueError(f"SynthConfig.{item.name} = {value}: need one or more positive values")
        if not 0 <= self.outline_fillet_draws <= self.outline_draws or self.feature_tries < 1:
            raise ValueError("SynthConfig: 0 <= outline_fillet_draws <= outline_draws and feature_tries >= 1 are "
                             "required")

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
    # parameters), sizes on a 1/16 grid; canonical, so one solid has one program (the toy
    # model's decoder predicts each argument on its own and would average a solid's encodings).
    "quickstart": SynthConfig(
        n_extrusions=(1, 2), holes=(0, 2), max_curves_per_loop=8,
        outer_shapes=_weights(rectangle=0.4, circle=0.3, rounded_rectangle=0.1, slot=0.1, l_shape=0.1)(),
        feature_shapes=_weights(circle=0.65, rectangle=0.35)(),
        fillet_prob=0.1,
        booleans=_weights(join=0.5, cut=0.5)(),
        extents=_weights(one_side=0.9, symmetric=0.1)(),
        planes=_weights(top=0.6, front=0.2, right=0.2)(),
        thickness=(0.1, 1.0), snap=8, canonical=True),
}
