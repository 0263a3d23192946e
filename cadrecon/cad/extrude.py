"""One sketch-extrude (DeepCAD's ``cadlib/extrude.py:Extrude``): a profile on the 256 canvas, the
plane it lies in, where the profile sits in 3-D and how large it is, extents and boolean."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cadrecon.cad import quantization as Q
from cadrecon.cad.constants import (
    ALL_COMMANDS,
    EXT_IDX,
    EXTENT_TYPE,
    EXTRUDE_OPERATIONS,
    JOIN,
    N_ARGS_SKETCH,
    NEW_BODY,
    PAD_VAL,
    SOL_IDX,
    TWO_SIDES,
)
from cadrecon.cad.errors import InvalidVector, LimitExceeded, MalformedSource, UnsupportedEntity, checked_lengths
from cadrecon.cad.geometry import ExtrudeGeom, PlaneGeom
from cadrecon.cad.plane import CoordSystem
from cadrecon.cad.sketch import Profile

# DeepCAD asserts |extent| <= 2 after normalization before quantizing (codes cover [-1, 1]).
MAX_ABS_EXTENT = 2.0

# Ext-row columns: theta, phi, gamma, px, py, pz, s, e1, e2 are 8-bit codes, then b and u.
_EXT_CODE_ARGS = ("theta", "phi", "gamma", "px", "py", "pz", "s", "e1", "e2")
_EXT_FIRST_COLUMN = 1 + N_ARGS_SKETCH  # 6


def _xyz(point: dict, what: str) -> np.ndarray:
    try:
        xyz = np.array([float(point["x"]), float(point["y"]), float(point["z"])])
    except (KeyError, TypeError, ValueError) as exc:
        raise MalformedSource(f"{what}: expected a vector with numeric x, y, z, got {point!r}") from exc
    checked_lengths(xyz, what)
    return xyz


def _distance(extent: dict, what: str) -> float:
    try:
        distance = float(extent["distance"]["value"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MalformedSource(f"{what}: no numeric distance.value") from exc
    checked_lengths((distance,), f"{what} distance.value")
    return distance


def _entity(entities: dict, entity_id: str, what: str) -> dict:
    entity = entities.get(entity_id) if isinstance(entities, dict) else None
    if not isinstance(entity, dict):
        raise MalformedSource(f"{what}: entity {entity_id!r} not found")
    return entity


@dataclass(frozen=True, eq=False)
class Extrude:
    """``sketch_pos`` is the 3-D position of the profile's start point and the plane origin;
    ``sketch_size`` the profile's bounding half-width in 3-D units. Numbers are floats, or 8-bit
    codes when ``is_quantized`` (the profile is on the canvas either way)."""

    profile: Profile
    plane: CoordSystem
    operation: int
    extent_type: int
    extent_one: float  # along +normal; negative in some data
    extent_two: float  # along -normal, TwoSides only
    sketch_pos: np.ndarray  # (3,)
    sketch_size: float
    is_quantized: bool = False

    @staticmethod
    def from_dict(data: dict, extrude_id: str) -> list[Extrude]:
        """The Extrude objects of one JSON ``ExtrudeFeature``: one per profile it extrudes.

        DeepCAD decomposes an n-profile extrude into n extrudes; a NewBody one becomes NewBody
        followed by n - 1 Joins. An extrude without profiles contributes nothing.
        """
        entities = data["entities"]
        entity = _entity(entities, extrude_id, "sequence")
        where = f"extrude {entity.get('name', extrude_id)!r}"
        start_type = (entity.get("start_extent") or {}).get("type")
        if start_type != "ProfilePlaneStartDefinition":
            raise UnsupportedEntity("start extent", start_type, where)

        references = entity.get("profiles")
        if not isinstance(references, list):
            raise MalformedSource(f"{where}: no 'profiles' list")
        sketches = []
        for k, reference in enumerate(references):
            try:
                sketch_id, profile_id = reference["sketch"], reference["profile"]
            except (KeyError, TypeError) as exc:
                raise MalformedSource(f"{where}, profile {k}: reference without sketch/profile") from exc
            sketch = _entity(entities, sketch_id, where)
            profile_stat = (sketch.get("profiles") or {}).get(profile_id)
            profile_where = f"{where}, sketch {sketch.get('name', sketch_id)!r}, profile {profile_id!r}"
            if profile_stat is None:
                raise MalformedSource(f"{profile_where}: not in the sketch")
            profile = Profile.from_dict(profile_stat, profile_where)
            transform = sketch.get("transform")
            if not isinstance(transform, dict):
                raise MalformedSource(f"{profile_where}: sketch has no transform")
            plane = CoordSystem.from_axes(_xyz(transform.get("z_axis"), "transform z_axis"),
                                          _xyz(transform.get("x_axis"), "transform x_axis"),
                                          _xyz(transform.get("y_axis"), "transform y_axis"))
            origin = _xyz(transform.get("origin"), "transform origin")
            # DeepCAD places the start point with the axes rebuilt from the angles, not the JSON axes.
            _, x_axis, y_axis = plane.axes()
            start = profile.start
            sketch_pos = start[0] * x_axis + start[1] * y_axis + origin
            sketches.append((profile.normalized(), plane, sketch_pos, profile.bbox_size))

        operation_name, extent_name = entity.get("operation"), entity.get("extent_type")
        if operation_name not in EXTRUDE_OPERATIONS:
            raise UnsupportedEntity("extrude operation", operation_name, where)
        if extent_name not in EXTENT_TYPE:
            raise UnsupportedEntity("extent type", extent_name, where)
        operation, extent_type = EXTRUDE_OPERATIONS.index(operation_name), EXTENT_TYPE.index(extent_name)
        extent_one = _distance(entity.get("extent_one"), f"{where} extent_one")
        extent_two = _distance(entity.get("extent_two"), f"{where} extent_two") if extent_type == TWO_SIDES else 0.0

        operations = [operation] * len(sketches)
        if operation == NEW_BODY:
            operations[1:] = [JOIN] * (len(sketches) - 1)
        return [Extrude(profile, plane, op, extent_type, extent_one, extent_two, sketch_pos, sketch_size)
                for (profile, plane, sketch_pos, sketch_size), op in zip(sketches, operations)]

    @staticmethod
    def from_vector(block: np.ndarray, first_row: int) -> Extrude:
        """A validated int64 block [SOL, ..., Ext]; ``first_row`` numbers its rows in errors."""
        if block[0, 0] != SOL_IDX:
            raise InvalidVector(f"sketch-extrude block starts with {ALL_COMMANDS[block[0, 0]]}, expected SOL",
                                first_row)
        ext_row = block[-1]
        ext_index = first_row + len(block) - 1
        for k, name in enumerate(_EXT_CODE_ARGS):
            code = ext_row[_EXT_FIRST_COLUMN + k]
            if not 0 <= code <= Q.CODE_MAX:
                raise InvalidVector(f"Ext {name} = {code} outside [0, {Q.CODE_MAX}]", ext_index)
        theta, phi, gamma, px, py, pz, size, e1, e2, operation, extent_type = (
            int(v) for v in ext_row[_EXT_FIRST_COLUMN:])
        if not 0 <= operation < len(EXTRUDE_OPERATIONS):
            raise InvalidVector(f"Ext b = {operation} is no operation (0..{len(EXTRUDE_OPERATIONS) - 1})", ext_index)
        if not 0 <= extent_type < len(EXTENT_TYPE):
            raise InvalidVector(f"Ext u = {extent_type} is no extent type (0..{len(EXTENT_TYPE) - 1})", ext_index)
        profile = Profile.from_vector(block[:-1], first_row)
        return Extrude(profile, CoordSystem.from_codes(theta, phi, gamma), operation, extent_type, e1, e2,
                       np.array([px, py, pz], dtype=np.int64), size, is_quantized=True)

    def transformed(self, translation, scale) -> Extrude:
        """3-D similarity of the sketch placement and extents (the canvas profile is unchanged)."""
        return replace(self, extent_one=self.extent_one * scale, extent_two=self.extent_two * scale,
                       sketch_pos=(self.sketch_pos + translation) * scale, sketch_size=self.sketch_size * scale)

    def quantized(self, where: str = "") -> Extrude:
        """Codes as DeepCAD's ``numericalize``; the sequence must be normalized first."""
        if self.is_quantized:
            return self
        for name, value in (("extent_one", self.extent_one), ("extent_two", self.extent_two)):
            if abs(value) > MAX_ABS_EXTENT:
                raise LimitExceeded(f"|{name}| after normalization", abs(value), MAX_ABS_EXTENT, where)
        return Extrude(self.profile.quantized(), self.plane.quantized(), int(self.operation),
                       int(self.extent_type), int(Q.position_to_code(self.extent_one)),
                       int(Q.position_to_code(self.extent_two)), Q.position_to_code(self.sketch_pos),
                       int(Q.size_to_code(self.sketch_size)), is_quantized=True)

    def dequantized(self) -> Extrude:
        """Codes back to floats as DeepCAD's ``denumericalize`` (the profile stays on the canvas)."""
        if not self.is_quantized:
            return self
        return Extrude(self.profile, self.plane.dequantized(), self.operation, self.extent_type,
                       float(Q.code_to_position(self.extent_one)), float(Q.code_to_position(self.extent_two)),
                       Q.code_to_position(self.sketch_pos), float(Q.code_to_size(self.sketch_size)))

    def to_vector(self, where: str = "") -> np.ndarray:
        """(n_rows, 17): the profile's loops, then the Ext row."""
        if not self.is_quantized:
            raise ValueError("Extrude.to_vector needs a quantized extrude (call quantized() first)")
        ext_row = np.array([EXT_IDX, *[PAD_VAL] * N_ARGS_SKETCH, *self.plane.codes, *self.sketch_pos,
                            self.sketch_size, self.extent_one, self.extent_two, self.operation, self.extent_type],
                           dtype=np.int64)
        return np.concatenate([self.profile.to_vector(where), ext_row[np.newaxis]], axis=0)

    def to_geometry(self) -> ExtrudeGeom:
        """What DeepCAD's ``create_by_extrude`` builds from: plane at ``sketch_pos``, local curves."""
        extrude = self.dequantized()
        normal, x_axis, y_axis = extrude.plane.axes()
        plane = PlaneGeom(origin=np.asarray(extrude.sketch_pos, dtype=float), x_axis=x_axis, y_axis=y_axis,
                          normal=normal)
        return ExtrudeGeom(plane=plane, loops=extrude.profile.to_geometry(extrude.sketch_size),
                           extent_one=float(extrude.extent_one), extent_two=float(extrude.extent_two),
                           operation=int(extrude.operation), extent_type=int(extrude.extent_type))
