"""B-Rep kernel: geometry IR (:mod:`cadrecon.cad.geometry`) -> OpenCASCADE solid.

The solid is built with the same OCCT calls, in the same order, as DeepCAD's
``cadlib/visualize.py`` (``create_CAD`` / ``create_by_extrude`` / ``create_profile_face``), so a
program gives DeepCAD's solid, its failures included:

* the sketch plane is ``gp_Pln(gp_Ax3(origin, normal, x_axis))``; local points map to 3-D as
  ``origin + u * x_axis + v * y_axis``;
* zero-length lines (``np.allclose(start, end)``) are skipped, lines are ``MakeEdge(p0, p1)``,
  circles ``gp_Circ(gp_Ax2(center, normal), |r|)``, arcs ``GC_MakeArcOfCircle(start, mid, end)``;
* the first loop is the outer wire of ``BRepBuilderAPI_MakeFace``, every other loop is added
  reversed, as a hole;
* one prism along ``normal * e1``; Symmetric fuses a second prism along ``-normal * e1``, TwoSides
  one along ``-normal * e2`` (two prisms and a fuse, not one longer prism: same solid as DeepCAD,
  including its seam edges and its failures);
* the first extrusion is the body whatever its operation; NewBody/Join fuse, Cut cuts, Intersect
  takes the common part.

Where DeepCAD builds silently but the result is not one valid solid (open wire, BRepCheck failure,
several or no solids) the build still returns the shape, so the evaluation protocol can sample it
as DeepCAD does, and :class:`BuildResult` says what is wrong; ``strict=True`` raises instead.

``lenient=True`` is ``create_CAD`` for any codes (:mod:`cadrecon.cad.deepcad_decoding`): the
first extrusion's operation is ignored, a later one whose operation matches no branch is built
and then left out (the body is kept), an extent type other than Symmetric / TwoSides extrudes
one side, and a null OCCT result is passed on as pythonocc passes ``None``: it fails the next
call that uses it, and a null final shape is returned (DeepCAD's sampling of it fails).
Otherwise an unknown operation or extent type, and any null result, is a KernelError.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from OCP.BRep import BRep_Tool
from OCP.BRepAlgoAPI import BRepAlgoAPI_Common, BRepAlgoAPI_Cut, BRepAlgoAPI_Fuse
from OCP.BRepBuilderAPI import (
    BRepBuilderAPI_MakeEdge,
    BRepBuilderAPI_MakeFace,
    BRepBuilderAPI_MakeWire,
    BRepBuilderAPI_WireDone,
)
from OCP.BRepCheck import BRepCheck_Analyzer, BRepCheck_NoError
from OCP.BRepGProp import BRepGProp
from OCP.BRepPrimAPI import BRepPrimAPI_MakePrism
from OCP.GC import GC_MakeArcOfCircle
from OCP.gp import gp_Ax2, gp_Ax3, gp_Circ, gp_Dir, gp_Pln, gp_Pnt, gp_Vec
from OCP.GProp import GProp_GProps
from OCP.TopAbs import TopAbs_SOLID
from OCP.TopExp import TopExp_Explorer
from OCP.TopoDS import TopoDS, TopoDS_Edge, TopoDS_Face, TopoDS_Shape, TopoDS_Wire

from cadrecon.cad import constants as C
from cadrecon.cad.errors import CadError
from cadrecon.cad.geometry import ArcGeom, CircleGeom, CurveGeom, ExtrudeGeom, LineGeom, PlaneGeom, ProgramGeom

T = TypeVar("T")
ShapeT = TypeVar("ShapeT", bound=TopoDS_Shape)


class KernelError(CadError):
    """A program that the kernel cannot turn into a solid; ``reason`` says where and why."""


class InvalidSolidError(KernelError):
    """Strict mode: the program built, but not into one valid solid with closed wires."""


class EmptyShapeError(KernelError):
    """The shape has no geometry to mesh or sample (void bounding box, no triangles)."""


@dataclass
class BuildResult:
    """The built shape and what is known about its validity.

    ``reason`` is None exactly when the shape is one BRepCheck-valid solid built from closed
    wires (``ok``); otherwise it lists every problem found.
    """

    shape: TopoDS_Shape
    n_solids: int
    valid: bool  # BRepCheck_Analyzer(shape).IsValid() on the final shape
    wires_closed: bool  # every profile loop of every extrusion is a closed wire
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None


def occt_call(what: str, call: Callable[[], T]) -> T:
    """Run one OCCT call, turning any failure into a KernelError naming ``what``.

    OCP maps every OCCT exception type to its own class deriving from ``Exception`` directly
    (not from a common OCCT base), so only ``Exception`` catches them all.
    """
    try:
        return call()
    except KernelError:
        raise
    except Exception as exc:  # noqa: BLE001 - see docstring
        message = str(exc).strip()
        raise KernelError(f"{what}: {type(exc).__name__}{': ' + message if message else ''}") from exc


def _shape(what: str, call: Callable[[], ShapeT]) -> ShapeT:
    """``occt_call`` for a call returning a shape: a null shape (some failed OCCT algorithms
    return one instead of raising) is an error too."""
    shape = occt_call(what, call)
    if shape.IsNull():
        raise KernelError(f"{what}: OCCT returned a null shape")
    return shape


def _nullable(what: str, call: Callable[[], ShapeT], lenient: bool) -> ShapeT | None:
    """``_shape``, or with ``lenient`` pythonocc's convention: a null result comes back as None."""
    if not lenient:
        return _shape(what, call)
    shape = occt_call(what, call)
    return None if shape.IsNull() else shape


def _operand(what: str, shape: ShapeT | None) -> ShapeT:
    """A shape passed to an OCCT call: None (a null result passed on) fails that call, as
    pythonocc's type check of the argument does."""
    if shape is None:
        raise KernelError(f"{what}: an input is a null shape")
    return shape


def _point(plane: PlaneGeom, uv: np.ndarray) -> gp_Pnt:
    """``PlaneGeom.to_3d`` for one point, without its broadcasting (hot: every curve end point)."""
    x, y, z = (plane.origin + uv[0] * plane.x_axis + uv[1] * plane.y_axis).tolist()
    return gp_Pnt(x, y, z)


def _same_point(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.allclose(a, b)`` (DeepCAD's zero-length test) for finite 2-D points, 4x cheaper."""
    return bool(np.all(np.abs(a - b) <= 1e-8 + 1e-5 * np.abs(b)))


def _direction(vector: np.ndarray) -> gp_Dir:
    return gp_Dir(*(float(c) for c in vector))


def _edge(curve: CurveGeom, plane: PlaneGeom, where: str) -> TopoDS_Edge | None:
    """One sketch curve as an edge in 3-D; None for a zero-length line, which DeepCAD skips."""
    if isinstance(curve, LineGeom):
        if _same_point(curve.start, curve.end):
            return None
        start, end = _point(plane, curve.start), _point(plane, curve.end)
        return occt_call(f"{where} (line)", lambda: BRepBuilderAPI_MakeEdge(start, end).Edge())
    if isinstance(curve, CircleGeom):
        center = _point(plane, curve.center)
        radius = abs(float(curve.radius))

        def make_circle() -> TopoDS_Edge:
            return BRepBuilderAPI_MakeEdge(gp_Circ(gp_Ax2(center, _direction(plane.normal)), radius)).Edge()

        return occt_call(f"{where} (circle)", make_circle)
    if isinstance(curve, ArcGeom):
        start, mid, end = (_point(plane, p) for p in (curve.start, curve.mid, curve.end))
        return occt_call(f"{where} (arc)",
                         lambda: BRepBuilderAPI_MakeEdge(GC_MakeArcOfCircle(start, mid, end).Value()).Edge())
    raise KernelError(f"{where}: unknown curve type {type(curve).__name__}")


def _wire(loop: list[CurveGeom], plane: PlaneGeom, where: str) -> TopoDS_Wire:
    """The loop's edges chained in order by ``BRepBuilderAPI_MakeWire``.

    Like DeepCAD, an edge that does not connect does not stop the loop (MakeWire leaves it out
    and a later edge may connect again); only a wire that is not done at the end fails, and its
    error then names the first curve that did not connect.
    """
    builder = BRepBuilderAPI_MakeWire()
    first_failure = ""
    for k, curve in enumerate(loop):
        edge = _edge(curve, plane, f"{where}, curve {k}")
        if edge is None:
            continue
        occt_call(f"{where}, curve {k}: joining the wire", lambda: builder.Add(edge))
        if not first_failure and builder.Error() != BRepBuilderAPI_WireDone:
            first_failure = f", curve {k}: {builder.Error().name.removeprefix('BRepBuilderAPI_')}"
    if not builder.IsDone():
        raise KernelError(f"{where}{first_failure or ': no edges'}: wire not done")
    return occt_call(f"{where}: wire", builder.Wire)


def _check_finite(extrude: ExtrudeGeom, where: str) -> None:
    """Reject NaN/inf before they reach OCCT, where they can hang an algorithm instead of failing."""
    plane = extrude.plane
    numbers = [plane.origin, plane.x_axis, plane.y_axis, plane.normal, extrude.extent_one, extrude.extent_two]
    for curve in (c for loop in extrude.loops for c in loop):
        if isinstance(curve, CircleGeom):
            numbers += [curve.center, curve.radius]
        elif isinstance(curve, LineGeom):
            numbers += [curve.start, curve.end]
        else:
            numbers += [curve.start, curve.mid, curve.end]
    if not all(np.all(np.isfinite(np.asarray(n, dtype=float))) for n in numbers):
        raise KernelError(f"{where}: non-finite coordinate or extent")


def _face_statuses(face: TopoDS_Face) -> list[str]:
    """BRepCheck's complaints about a profile face (none when valid), e.g.
    InvalidImbricationOfWires (a hole outside the outer loop), IntersectingWires (loops that
    cross), UnorientableShape (a self-intersecting loop), BadOrientationOfSubshape (a hole wound
    the same way as the outer loop, so that reversing it makes it material)."""
    analyzer = BRepCheck_Analyzer(face)
    if analyzer.IsValid():
        return []
    result = analyzer.Result(face)
    statuses = [] if result is None else [s.name for s in result.Status() if s != BRepCheck_NoError]
    return [s.removeprefix("BRepCheck_") for s in statuses] or ["invalid sub-shape"]


@dataclass
class _Extrusion:
    solid: TopoDS_Shape | None  # before the boolean with the body
    face: TopoDS_Face  # its profile, kept to explain an invalid result
    open_loops: list[int]


def _extrusion(extrude: ExtrudeGeom, where: str, lenient: bool = False) -> _Extrusion:
    """One sketch-extrude as DeepCAD's ``create_by_extrude`` builds it (``solid`` None: a null
    result, passed on in lenient mode)."""
    _check_finite(extrude, where)
    if not lenient and extrude.extent_type not in (C.ONE_SIDE, C.SYMMETRIC, C.TWO_SIDES):
        raise KernelError(f"{where}: unknown extent type {extrude.extent_type}")
    if not extrude.loops:
        raise KernelError(f"{where}: profile has no loops")
    plane = extrude.plane
    wires = [_wire(loop, plane, f"{where}, loop {j}") for j, loop in enumerate(extrude.loops)]

    def make_face() -> TopoDS_Face:
        frame = gp_Pln(gp_Ax3(_point(plane, np.zeros(2)), _direction(plane.normal), _direction(plane.x_axis)))
        builder = BRepBuilderAPI_MakeFace(frame, wires[0])
        for hole in wires[1:]:
            builder.Add(TopoDS.Wire_s(hole.Reversed()))
        return builder.Face()

    face = _shape(f"{where}: face", make_face)

    normal = gp_Vec(_direction(plane.normal))
    forward = normal.Multiplied(float(extrude.extent_one))
    what = f"{where}: extrude"
    body = _nullable(what, lambda: BRepPrimAPI_MakePrism(face, forward).Shape(), lenient)
    if extrude.extent_type in (C.SYMMETRIC, C.TWO_SIDES):
        backward = (forward.Reversed() if extrude.extent_type == C.SYMMETRIC
                    else normal.Reversed().Multiplied(float(extrude.extent_two)))
        other = _nullable(what, lambda: BRepPrimAPI_MakePrism(face, backward).Shape(), lenient)
        first, second = _operand(what, body), _operand(what, other)
        body = _nullable(what, lambda: BRepAlgoAPI_Fuse(first, second).Shape(), lenient)
    return _Extrusion(solid=body, face=face,
                      open_loops=[j for j, wire in enumerate(wires) if not BRep_Tool.IsClosed_s(wire)])


_BOOLEANS = {
    C.NEW_BODY: BRepAlgoAPI_Fuse,
    C.JOIN: BRepAlgoAPI_Fuse,
    C.CUT: BRepAlgoAPI_Cut,
    C.INTERSECT: BRepAlgoAPI_Common,
}


def apply_boolean(operation: int, body: TopoDS_Shape | None, tool: TopoDS_Shape | None, where: str,
                  lenient: bool = False) -> TopoDS_Shape | None:
    """``body`` combined with ``tool`` by DeepCAD's boolean of ``operation`` (a new body is a
    fuse, as in ``create_CAD``); KernelError naming ``where`` when OCCT fails. With ``lenient``
    (see the module docstring) an unknown operation leaves ``body`` as it is, and a null result
    comes back as None."""
    if operation not in _BOOLEANS:
        if lenient:
            return body
        raise KernelError(f"{where}: unknown operation {operation}")
    boolean = _BOOLEANS[operation]
    what = f"{where}: {C.EXTRUDE_OPERATIONS[operation]} boolean"
    first, second = _operand(what, body), _operand(what, tool)
    return _nullable(what, lambda: boolean(first, second).Shape(), lenient)


def count_solids(shape: TopoDS_Shape) -> int:
    explorer = TopExp_Explorer(shape, TopAbs_SOLID)
    count = 0
    while explorer.More():
        count += 1
        explorer.Next()
    return count


def is_valid(shape: TopoDS_Shape) -> bool:
    """BRepCheck_Analyzer's verdict (what cadquery's ``Shape.isValid`` returns)."""
    return bool(BRepCheck_Analyzer(shape).IsValid())


def shape_volume(shape: TopoDS_Shape) -> float:
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    return float(props.Mass())


def build_solid(program: ProgramGeom, strict: bool = False, lenient: bool = False) -> BuildResult:
    """Execute a program into a shape the way DeepCAD's ``create_CAD`` does.

    Raises KernelError when OCCT cannot build it (bad curve, disconnected wire, failed prism or
    boolean, empty program). With ``strict`` it also raises InvalidSolidError when the shape is
    not one valid solid with closed wires; otherwise that is reported in the BuildResult.
    ``lenient``: ``create_CAD`` for any operation and extent code (module docstring); a null
    final shape is returned as a null ``TopoDS_Shape`` with 0 solids.
    """
    if not program:
        raise KernelError("program has no extrusions")
    problems: list[str] = []
    extrusions: list[_Extrusion] = []
    body: TopoDS_Shape | None = None
    for i, extrude in enumerate(program):
        where = f"extrusion {i}"
        if not lenient and extrude.operation not in _BOOLEANS:
            raise KernelError(f"{where}: unknown operation {extrude.operation}")
        extrusion = _extrusion(extrude, where, lenient)
        extrusions.append(extrusion)
        if extrusion.open_loops:
            problems.append(f"{where}: open wire in loop(s) {extrusion.open_loops}")
            if strict:
                raise InvalidSolidError(problems[0])
        body = extrusion.solid if i == 0 else apply_boolean(extrude.operation, body, extrusion.solid, where, lenient)
    if body is None:  # lenient only: pythonocc's create_CAD returns None
        problems.append("OCCT returned a null shape")
        return BuildResult(shape=TopoDS_Shape(), n_solids=0, valid=False,
                           wires_closed=not any(e.open_loops for e in extrusions), reason="; ".join(problems))
    n_solids = count_solids(body)
    valid = is_valid(body)
    if not valid:
        # Profile faces are checked only to explain an invalid result (a few ms per program
        # otherwise): a defect of a profile that the result does not inherit is no defect.
        for i, extrusion in enumerate(extrusions):
            statuses = _face_statuses(extrusion.face)
            if statuses:
                problems.append(f"extrusion {i}: invalid profile face ({', '.join(statuses)})")
        problems.append("BRepCheck reports the shape invalid")
    if n_solids != 1:
        problems.append(f"{n_solids} solids instead of 1")
    reason = "; ".join(problems) or None
    if strict and reason is not None:
        raise InvalidSolidError(reason)
    return BuildResult(shape=body, n_solids=n_solids, valid=valid,
                       wires_closed=not any(e.open_loops for e in extrusions), reason=reason)
