"""The CAD program representation against DeepCAD: exact vectors for the reference fixtures,
DeepCAD's accept/reject decisions and quirks, the vector grammar, and fuzzed decoding."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from conftest import DEEPCAD, requires_deepcad
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cadrecon.cad import constants as C
from cadrecon.cad.curves import Arc, Circle, Line, cross2
from cadrecon.cad.deepcad_io import read_cad_json
from cadrecon.cad.errors import CadError, EmptyProgram, InvalidVector, LimitExceeded, MalformedSource, UnsupportedEntity
from cadrecon.cad.geometry import ArcGeom, CircleGeom, LineGeom
from cadrecon.cad.plane import CoordSystem
from cadrecon.cad.sequence import CADSequence
from cadrecon.cad.sketch import Loop

JSON_DIR = DEEPCAD / "cad_json" / "0000"
REFERENCE_IDS = sorted(p.stem for p in (DEEPCAD / "reference" / "vec").glob("*.npy"))
ALL_IDS = sorted(p.stem for p in JSON_DIR.glob("*.json"))
# Row counts of DeepCAD's own json2vec output for the fixtures without a stored reference
# vector (deepcad/SOURCES.md), and its three non-conversions.
HELD_BACK_ROWS = {"00000102": 4, "00000119": 7, "00000132": 6, "00000133": 6, "00000134": 7, "00000144": 8,
                  "00000168": 13, "00000178": 4, "00000190": 7, "00000251": 4, "00000257": 6, "00000272": 7,
                  "00000329": 16, "00000330": 25}
FAILED_IDS = {"00000076", "00000175"}
REJECTED_IDS = {"00000137"}


def load(data_id: str) -> dict:
    with open(JSON_DIR / f"{data_id}.json") as fp:
        return json.load(fp)


def vectorize_dict(data: dict) -> np.ndarray:
    return CADSequence.from_dict(data).normalized().quantized().to_vector()


def vectorize_id(data_id: str) -> np.ndarray:
    return read_cad_json(JSON_DIR / f"{data_id}.json").normalized().quantized().to_vector()


def reference(data_id: str) -> np.ndarray:
    return np.load(DEEPCAD / "reference" / "vec" / f"{data_id}.npy")


def accepted_ids() -> list[str]:
    return [i for i in ALL_IDS if i not in FAILED_IDS | REJECTED_IDS]


def row(command: int, **args: int) -> list[int]:
    values = [command] + [C.PAD_VAL] * C.N_ARGS
    for name, value in args.items():
        values[1 + C.ARG_NAMES.index(name)] = value
    return values


SOL, EOS = row(C.SOL_IDX), row(C.EOS_IDX)
EXT = row(C.EXT_IDX, theta=128, phi=128, gamma=128, px=128, py=128, pz=128, s=96, e1=140, e2=128, b=0, u=0)


def square_block(size: int = 60) -> list[list[int]]:
    a, b = 128, 128 + size
    return [SOL, row(C.LINE_IDX, x=b, y=a), row(C.LINE_IDX, x=b, y=b), row(C.LINE_IDX, x=a, y=b),
            row(C.LINE_IDX, x=a, y=a), EXT]


def ext_rows(vec: np.ndarray) -> np.ndarray:
    return vec[vec[:, 0] == C.EXT_IDX]


def geometry_points(geometry) -> np.ndarray:
    """World points of every curve (ends, arc mids, circle extremes) and their extruded copies."""
    points = []
    for extrude in geometry:
        plane = extrude.plane
        for loop in extrude.loops:
            for curve in loop:
                if isinstance(curve, LineGeom):
                    uv = [curve.start, curve.end]
                elif isinstance(curve, ArcGeom):
                    uv = [curve.start, curve.mid, curve.end]
                else:
                    uv = [curve.center + curve.radius * d for d in np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])]
                base = plane.to_3d(np.array(uv))
                points += [base, base + plane.normal * extrude.extent_one]
    return np.concatenate(points)


# ------------------------------------------------------------------- DeepCAD's vectors


@requires_deepcad
@pytest.mark.parametrize("data_id", REFERENCE_IDS)
def test_json_vectorizes_to_deepcads_reference_vector(data_id):
    vec, expected = vectorize_id(data_id), reference(data_id)
    assert vec.dtype == expected.dtype == np.int64
    assert vec.shape == expected.shape
    np.testing.assert_array_equal(vec, expected)


@requires_deepcad
def test_accept_and_reject_decisions_match_deepcad():
    assert len(REFERENCE_IDS) == 7 and len(ALL_IDS) == 24
    assert sorted(accepted_ids()) == sorted(set(REFERENCE_IDS) | set(HELD_BACK_ROWS))
    for data_id, rows in HELD_BACK_ROWS.items():
        vec = vectorize_id(data_id)
        assert vec.shape == (rows, C.ROW_WIDTH), data_id
        assert vec[-1, 0] == C.EOS_IDX and (vec[:-1, 0] != C.EOS_IDX).all()
    for data_id in FAILED_IDS:
        with pytest.raises(EmptyProgram) as info:
            vectorize_id(data_id)
        assert info.value.status == "failed" and data_id in str(info.value) and "profiles" in info.value.reason
    with pytest.raises(LimitExceeded) as info:
        vectorize_id("00000137")
    error = info.value
    assert (error.status, error.limit, error.value, error.maximum) == ("rejected", "MAX_N_LOOPS", 18, C.MAX_N_LOOPS)
    assert "00000137" in str(error) and "18 > 6" in error.reason


@requires_deepcad
def test_vector_to_sequence_to_vector_is_the_identity_on_every_fixture():
    vectors = [vectorize_id(i) for i in accepted_ids()] + [reference(i) for i in REFERENCE_IDS]
    for vec in vectors:
        np.testing.assert_array_equal(CADSequence.from_vector(vec).to_vector(), vec)


@requires_deepcad
def test_decoding_never_mutates_its_input_and_accepts_float_vectors():
    vec = reference("00000070")
    frozen = vec.copy()
    frozen.flags.writeable = False
    as_int = CADSequence.from_vector(frozen)
    as_float = CADSequence.from_vector(vec.astype(float))  # what DeepCAD's evaluation passes
    geometry = as_int.to_geometry()
    as_int.to_vector()
    np.testing.assert_array_equal(frozen, vec)
    np.testing.assert_array_equal(geometry_points(geometry), geometry_points(as_float.to_geometry()))
    # Building the geometry does not consume the sequence (DeepCAD's denormalize does, in place).
    np.testing.assert_array_equal(as_int.to_vector(), vec)
    np.testing.assert_array_equal(geometry_points(as_int.to_geometry()), geometry_points(geometry))


@requires_deepcad
def test_json_and_vector_paths_give_the_same_geometry_up_to_quantization():
    for data_id in accepted_ids():
        sequence = read_cad_json(JSON_DIR / f"{data_id}.json").normalized()
        continuous = sequence.to_geometry()
        decoded = CADSequence.from_vector(sequence.quantized().to_vector()).to_geometry()
        assert len(continuous) == len(decoded), data_id
        for a, b in zip(continuous, decoded):
            np.testing.assert_allclose(a.plane.normal, b.plane.normal, atol=0.05, err_msg=data_id)
            np.testing.assert_allclose(a.plane.x_axis, b.plane.x_axis, atol=0.05, err_msg=data_id)
            np.testing.assert_allclose(a.plane.y_axis, b.plane.y_axis, atol=0.05, err_msg=data_id)
            assert len(a.loops) == len(b.loops) and (a.operation, a.extent_type) == (b.operation, b.extent_type)
        # Canvas rounding (half a code of s/95), s and position codes: well under 0.02 at scale 0.75.
        assert np.abs(geometry_points(continuous).max(0) - geometry_points(decoded).max(0)).max() < 0.02, data_id
        assert np.abs(geometry_points(continuous).min(0) - geometry_points(decoded).min(0)).max() < 0.02, data_id
        assert np.abs(geometry_points(continuous)).max() <= C.NORM_FACTOR + 1e-5  # Onshape bbox to ~1e-7


@requires_deepcad
def test_normalization_scales_about_the_origin_to_three_quarters():
    raw = CADSequence.from_dict(load("00000061"))
    normalized = raw.normalized()
    assert np.max(np.abs(normalized.bbox)) == pytest.approx(C.NORM_FACTOR)
    scale = C.NORM_FACTOR / np.max(np.abs(raw.bbox))
    for before, after in zip(raw.extrudes, normalized.extrudes):
        np.testing.assert_allclose(after.sketch_pos, before.sketch_pos * scale)
        assert after.sketch_size == pytest.approx(before.sketch_size * scale)
        assert after.extent_one == pytest.approx(before.extent_one * scale)
    profile = normalized.extrudes[0].profile
    np.testing.assert_array_equal(profile.start, [128.0, 128.0])
    assert profile.bbox_size == pytest.approx(95.0)


# ------------------------------------------------------------------------- DeepCAD's quirks


@requires_deepcad
def test_theta_pi_is_stored_as_255():
    np.testing.assert_array_equal(ext_rows(vectorize_id("00000330"))[2:4, 6:9], [[255, 128, 255], [255, 128, 255]])


@pytest.mark.parametrize("normal, x_axis, expected_normal, expected_x, expected_json_y", [
    ((-1, 0, 0), (0, 1, 0), (1, 0, 0), (0, -1, 0), (0, 0, -1)),
    # The JSON y axis (0.8, 0.6, 0) has x > 0 and survives: the JSON path's frame is left-handed.
    ((-0.6, 0.8, 0), (0, 0, 1), (0.6, -0.8, 0), (0, 0, 1), (0.8, 0.6, 0)),
    ((0, 0, -1), (1, 0, 0), (0, 0, -1), (1, 0, 0), (0, -1, 0)),  # x = 0: no flip
])
def test_arctan_phi_turns_frames_with_negative_x_normals_around(normal, x_axis, expected_normal, expected_x,
                                                                expected_json_y):
    normal, x_axis = np.array(normal, float), np.array(x_axis, float)
    json_plane = CoordSystem.from_axes(normal, x_axis, np.cross(normal, x_axis))
    vector_plane = CoordSystem.from_axes(normal, x_axis).quantized()
    for plane, expected_y in ((json_plane, expected_json_y), (vector_plane, np.cross(expected_normal, expected_x))):
        n, x, y = plane.axes()
        np.testing.assert_allclose(n, expected_normal, atol=0.03)
        np.testing.assert_allclose(x, expected_x, atol=0.03)
        np.testing.assert_allclose(y, expected_y, atol=0.03)


@requires_deepcad
def test_negative_x_normal_model_comes_out_rotated_on_both_paths():
    """docs/deepcad-format.md §3: sample 00000061 with its sketch normal turned to (-1, 0, 0)."""
    data = load("00000061")
    sketch = next(e for e in data["entities"].values() if e["type"] == "Sketch")
    for axis, value in (("z_axis", (-1, 0, 0)), ("x_axis", (0, 1, 0)), ("y_axis", (0, 0, -1))):
        sketch["transform"][axis] = dict(zip("xyz", map(float, value)))
    sequence = CADSequence.from_dict(data).normalized()
    for geometry in (sequence.to_geometry(), CADSequence.from_vector(sequence.quantized().to_vector()).to_geometry()):
        points = geometry_points(geometry)
        np.testing.assert_allclose(points.min(0), [0.0, -0.75, 0.0], atol=0.01)
        np.testing.assert_allclose(points.max(0), [0.0375, 0.0, 0.75], atol=0.01)


@requires_deepcad
def test_multi_profile_extrudes_decompose_into_newbody_then_joins():
    operations = {i: ext_rows(vectorize_id(i))[:, -2].tolist() for i in ("00000070", "00000073")}
    assert operations == {"00000070": [C.NEW_BODY, C.JOIN, C.JOIN],  # one NewBody extrude, 3 profiles
                          "00000073": [C.JOIN, C.JOIN, C.JOIN]}  # a Join extrude keeps Join
    data = load("00000070")
    next(e for e in data["entities"].values() if e["type"] == "ExtrudeFeature")["operation"] = "CutFeatureOperation"
    assert ext_rows(vectorize_dict(data))[:, -2].tolist() == [C.CUT] * 3


def test_loops_start_leftmost_chain_head_to_tail_and_run_counter_clockwise():
    corners = [np.array(p, float) for p in [(2, 0), (2, 2), (0, 2), (0, 0)]]
    # Clockwise, starting at a right corner, with one curve stored backwards.
    curves = [Line(corners[1], corners[0]), Line(corners[3], corners[0]), Line(corners[3], corners[2]),
              Line(corners[2], corners[1])]
    loop = Loop.from_curves(curves)
    np.testing.assert_array_equal(loop.start, [0, 0])
    for a, b in zip(loop.curves, loop.curves[1:] + loop.curves[:1]):
        np.testing.assert_array_equal(a.end, b.start)
    ends = np.array([c.end for c in loop.curves])
    signed_area = 0.5 * np.sum(ends[:, 0] * np.roll(ends[:, 1], -1) - np.roll(ends[:, 0], -1) * ends[:, 1])
    assert signed_area > 0


def test_profile_loops_are_sorted_by_bounding_box_minimum_not_by_is_outer():
    rows = [SOL, row(C.CIRCLE_IDX, x=150, y=150, r=10),  # hole first
            SOL, row(C.CIRCLE_IDX, x=140, y=140, r=40), EXT, EOS]
    sequence = CADSequence.from_vector(np.array(rows))
    np.testing.assert_array_equal([loop.curves[0].center for loop in sequence.extrudes[0].profile.loops],
                                  [[140, 140], [150, 150]])
    vec = sequence.to_vector()
    np.testing.assert_array_equal(vec[[1, 3], 1:3], [[140, 140], [150, 150]])


def test_arc_flag_is_computed_on_rounded_points_and_the_sweep_code_is_at_least_one():
    center = np.array([105.0, 90.0])
    # A clockwise float arc whose mid point rounds onto the chord: DeepCAD's flag says ccw (1).
    arc = Arc(start=np.array([100.0, 100.0]), end=np.array([110.0, 100.0]), mid=np.array([105.0, 100.3]),
              center=center, radius=11.18, start_angle=0.0, end_angle=0.001)
    vec = arc.quantized().to_vector()
    assert (vec[C.ARG_NAMES.index("alpha") + 1], vec[C.ARG_NAMES.index("f") + 1]) == (1, 1)


def test_arc_with_coincident_end_points_has_no_geometry_but_keeps_its_row():
    rows = [SOL, row(C.LINE_IDX, x=200, y=128), row(C.ARC_IDX, x=200, y=128, alpha=10, f=0),
            row(C.LINE_IDX, x=200, y=200), row(C.LINE_IDX, x=128, y=128), EXT, EOS]
    vec = np.array(rows)
    sequence = CADSequence.from_vector(vec)
    loop = sequence.to_geometry()[0].loops[0]
    assert [type(c) for c in loop] == [LineGeom] * 3  # DeepCAD decodes it as a zero-length line and skips it
    np.testing.assert_array_equal(sequence.to_vector(), vec)


def test_decoded_arcs_carry_deepcads_mid_point():
    # A quarter arc (sweep code 64) counter-clockwise from (128,128) to (223,223) about (128,223).
    rows = [SOL, row(C.ARC_IDX, x=223, y=223, alpha=64, f=1), row(C.LINE_IDX, x=128, y=223),
            row(C.LINE_IDX, x=128, y=128), EXT, EOS]
    extrude = CADSequence.from_vector(np.array(rows)).to_geometry()[0]
    arc = next(c for c in extrude.loops[0] if isinstance(c, ArcGeom))
    scale = (96 / 256 * 2) / 95  # s code 96; local = (canvas - 128) * s / 95
    center, radius = np.array([0.0, 95.0]) * scale, 95 * scale  # centre on the left of the chord
    for point in (arc.start, arc.mid, arc.end):
        assert np.linalg.norm(point - center) == pytest.approx(radius)
    np.testing.assert_allclose(arc.mid, center + radius * np.array([np.sqrt(0.5), -np.sqrt(0.5)]))


@requires_deepcad
def test_vector_path_rebuilds_y_and_json_path_keeps_the_json_y_axis():
    data = load("00000061")
    sketch = next(e for e in data["entities"].values() if e["type"] == "Sketch")
    sketch["transform"]["y_axis"] = {"x": 0.0, "y": -1.0, "z": 0.0}  # a left-handed JSON frame
    sequence = CADSequence.from_dict(data).normalized()
    np.testing.assert_allclose(sequence.to_geometry()[0].plane.y_axis, [0, -1, 0], atol=1e-12)
    decoded = CADSequence.from_vector(sequence.quantized().to_vector()).to_geometry()[0].plane
    np.testing.assert_allclose(decoded.y_axis, np.cross(decoded.normal, decoded.x_axis))
    np.testing.assert_allclose(decoded.y_axis, [0, 1, 0], atol=1e-12)


# ---------------------------------------------------------------------- typed errors (JSON)


def first_extrude(data: dict) -> dict:
    return next(e for e in data["entities"].values() if e["type"] == "ExtrudeFeature")


def extruded_profile(data: dict) -> dict:
    """The one profile sample 00000061 extrudes (its sketch has two more, unused)."""
    sketch = next(e for e in data["entities"].values() if e["type"] == "Sketch")
    return sketch["profiles"][first_extrude(data)["profiles"][0]["profile"]]


def mutate(data_id: str, change) -> dict:
    data = load(data_id)
    change(data)
    return data


@requires_deepcad
@pytest.mark.parametrize("change, error, text", [
    (lambda d: extruded_profile(d)["loops"][0]["profile_curves"][0].update(type="Spline3D"),
     UnsupportedEntity, "Spline3D"),
    (lambda d: first_extrude(d).update(extent_type="ThroughAllExtentType"), UnsupportedEntity, "ThroughAll"),
    (lambda d: first_extrude(d).update(operation="ShellFeatureOperation"), UnsupportedEntity, "Shell"),
    (lambda d: first_extrude(d).update(start_extent={"type": "ProfileOffsetStartDefinition"}),
     UnsupportedEntity, "start extent"),
    (lambda d: d.pop("properties"), MalformedSource, "properties"),
    (lambda d: [d["entities"].pop(k) for k in [k for k, e in d["entities"].items() if e["type"] == "Sketch"]],
     MalformedSource, "not found"),
    (lambda d: first_extrude(d)["extent_one"]["distance"].update(value="thick"), MalformedSource, "distance"),
    (lambda d: first_extrude(d)["extent_one"]["distance"].update(value=1.0), LimitExceeded, "extent_one"),
    (lambda d: d["sequence"].clear(), EmptyProgram, "no extrusion"),
    (lambda d: extruded_profile(d).update(loops=[]), EmptyProgram, "no loops"),
    (lambda d: extruded_profile(d)["loops"][0].update(profile_curves=[]), EmptyProgram, "no curves"),
])
def test_unconvertible_json_raises_a_typed_error_with_its_reason(change, error, text):
    data = mutate("00000061", change)
    with pytest.raises(error) as info:
        vectorize_dict(data)
    assert isinstance(info.value, CadError) and isinstance(info.value, ValueError)
    assert text in info.value.reason


def repeat_extrudes(data_id: str, times: int) -> dict:
    data = load(data_id)
    extrude_items = [item for item in data["sequence"] if item["type"] == "ExtrudeFeature"]
    data["sequence"] = extrude_items * times
    return data


@requires_deepcad
@pytest.mark.parametrize("data_id, times, limit, value", [
    ("00000007", 11, "MAX_N_EXT", 11),
    ("00000329", 4, "MAX_TOTAL_LEN", 61),
])
def test_programs_beyond_deepcads_limits_are_rejected(data_id, times, limit, value):
    with pytest.raises(LimitExceeded) as info:
        vectorize_dict(repeat_extrudes(data_id, times))
    assert (info.value.limit, info.value.value, info.value.status) == (limit, value, "rejected")


@requires_deepcad
def test_limits_are_inclusive_at_the_boundary():
    assert len(vectorize_dict(repeat_extrudes("00000007", 10))) == 10 * 3 + 1
    assert len(vectorize_dict(repeat_extrudes("00000329", 3))) == 3 * 15 + 1


def polygon_loop_json(n_sides: int) -> dict:
    """A JSON loop: a regular polygon of ``n_sides`` lines."""
    angles = np.linspace(0, 2 * np.pi, n_sides, endpoint=False)
    corners = [{"x": float(np.cos(a)) * 0.1, "y": float(np.sin(a)) * 0.1, "z": 0.0} for a in angles]
    return {"is_outer": True, "profile_curves": [
        {"type": "Line3D", "start_point": corners[i], "end_point": corners[(i + 1) % n_sides]}
        for i in range(n_sides)]}


@requires_deepcad
@pytest.mark.parametrize("n_sides, accepted", [(14, True), (15, False)])
def test_a_loop_may_have_at_most_14_curves(n_sides, accepted):
    data = load("00000061")
    extruded_profile(data)["loops"] = [polygon_loop_json(n_sides)]
    if accepted:
        assert len(vectorize_dict(data)) == 1 + n_sides + 1 + 1
        return
    with pytest.raises(LimitExceeded) as info:
        vectorize_dict(data)
    assert (info.value.limit, info.value.value) == ("MAX_N_CURVES", 16)


def test_errors_survive_pickling_with_their_attributes():
    error = LimitExceeded("MAX_N_LOOPS", 18, 6, "extrusion 0", source="a.json")
    copy_ = pickle.loads(pickle.dumps(error))
    assert type(copy_) is LimitExceeded and str(copy_) == str(error)
    assert (copy_.limit, copy_.value, copy_.maximum, copy_.source, copy_.status) == (
        "MAX_N_LOOPS", 18, 6, "a.json", "rejected")
    invalid = pickle.loads(pickle.dumps(InvalidVector("bad", 3)))
    assert (invalid.row, invalid.reason) == (3, "row 3: bad")


# -------------------------------------------------------------------- vector grammar


@pytest.mark.parametrize("vec, text", [
    (np.zeros((4, 16), int), "shape"),
    (np.zeros(17, int), "shape"),
    (np.zeros((0, 17), int), "shape"),
    (np.array(square_block() + [EOS], float) + 0.5, "integer"),
    (np.where(np.array(square_block() + [EOS]) == 96, np.nan, np.array(square_block() + [EOS], float)), "non-finite"),
    (np.array([["a"] * 17]), "dtype"),
    (np.array([SOL, row(7, x=1, y=1), EXT, EOS]), "command code 7"),
    (np.array([SOL, row(C.LINE_IDX, x=1, y=1), EOS]), "no Ext"),
    (np.array([row(C.LINE_IDX, x=1, y=1)] + square_block() + [EOS]), "expected SOL"),
    (np.array([SOL, SOL, EXT, EOS]), "no curves"),
    (np.array([SOL, EOS, row(C.LINE_IDX, x=1, y=1), EXT, EOS]), "no curves"),
    (np.array([SOL, row(C.LINE_IDX, x=256, y=1), EXT, EOS]), "x = 256"),
    (np.array([SOL, row(C.LINE_IDX, x=-1, y=1), EXT, EOS]), "x = -1"),
    (np.array([SOL, row(C.ARC_IDX, x=9, y=1, alpha=0, f=1), EXT, EOS]), "alpha = 0"),
    (np.array([SOL, row(C.ARC_IDX, x=9, y=1, alpha=9, f=2), EXT, EOS]), "f = 2"),
    (np.array([SOL, row(C.CIRCLE_IDX, x=9, y=9, r=0), EXT, EOS]), "r = 0"),
    (np.array(square_block()[:-1] + [EXT[:15] + [4, 0], EOS]), "b = 4"),
    (np.array(square_block()[:-1] + [EXT[:16] + [3], EOS]), "u = 3"),
    (np.array(square_block()[:-1] + [[C.EXT_IDX] + EXT[1:6] + [300] + EXT[7:], EOS]), "theta = 300"),
])
def test_grammar_violations_raise_invalid_vector(vec, text):
    with pytest.raises(InvalidVector) as info:
        CADSequence.from_vector(vec)
    assert text in info.value.reason


def test_decoding_follows_deepcad_where_it_is_lenient():
    block = square_block()
    tail = [row(C.LINE_IDX, x=5, y=5), EOS, EOS]  # rows after the last Ext are ignored
    eos_inside = block[:3] + [EOS] + block[3:]  # rows after an EOS inside a block are ignored
    empty_loop = [SOL] + block  # a loop without curves is dropped
    for rows in (block + tail, eos_inside + [EOS], empty_loop + [EOS]):
        sequence = CADSequence.from_vector(np.array(rows))
        assert len(sequence) == 1
    assert len(CADSequence.from_vector(np.array(eos_inside + [EOS])).extrudes[0].profile.loops[0].curves) == 2
    unpadded = np.array(block + [EOS])
    np.testing.assert_array_equal(CADSequence.from_vector(np.array(block)).to_vector(), unpadded)  # no EOS needed


# ------------------------------------------------------------------------------ fuzzing

reference_vectors = [reference(i) for i in REFERENCE_IDS]
codes = st.integers(-2, 258)


def decode_or_typed_error(vec) -> None:
    """The fuzzing contract: geometry, or a CadError; and whatever decodes re-encodes canonically."""
    try:
        sequence = CADSequence.from_vector(vec)
        geometry = sequence.to_geometry()
    except CadError:
        return
    assert len(geometry) == len(sequence) >= 1
    for extrude in geometry:
        assert np.isfinite(extrude.plane.origin).all() and np.isfinite(extrude.extent_one)
        for curve in (c for loop in extrude.loops for c in loop):
            parts = [curve.center, curve.radius] if isinstance(curve, CircleGeom) else [curve.start, curve.end]
            assert all(np.isfinite(p).all() for p in parts)
    try:
        sequence.to_vector()
    except LimitExceeded:
        pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.int64, st.tuples(st.integers(0, 40), st.integers(16, 18)), elements=codes),
       st.sampled_from([np.int64, np.float64, np.int16]))
def test_fuzz_random_arrays_decode_or_raise_cad_errors(vec, dtype):
    if vec.shape[1] == C.ROW_WIDTH and len(vec):
        vec[:, 0] = np.clip(vec[:, 0], -1, 6)  # command codes near the valid range get further
    decode_or_typed_error(vec.astype(dtype))


@requires_deepcad
@settings(max_examples=200, deadline=None)
@given(st.sampled_from(range(len(reference_vectors))), st.integers(0, 60), st.lists(
    st.tuples(st.integers(0, 59), st.integers(0, 16), codes), max_size=4))
def test_fuzz_truncated_and_mutated_real_vectors_decode_or_raise_cad_errors(which, length, mutations):
    vec = reference_vectors[which][:length].copy()
    for r, c, value in mutations:
        if len(vec):
            vec[r % len(vec), c] = value
    decode_or_typed_error(vec)


def simple_program(seed: int) -> np.ndarray:
    """A grammatical vector whose loops are simple: convex polygons (lines, gentle outward arcs) or
    circles, with random plane, placement and extrusion codes."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(rng.integers(1, 4)):
        for _ in range(rng.integers(1, 4)):
            rows.append(SOL)
            cx, cy, radius = rng.integers(90, 166, 2).tolist() + [int(rng.integers(20, 86))]
            angles = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 9)))
            corners = np.round(np.stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles)], 1)).astype(int)
            corners = corners[np.r_[True, (np.diff(corners, axis=0) != 0).any(1)]]
            if rng.random() < 0.3 or len(corners) < 3 or (corners[0] == corners[-1]).all():
                rows.append(row(C.CIRCLE_IDX, x=cx, y=cy, r=radius))
                continue
            for x, y in corners.tolist():
                rows.append(row(C.LINE_IDX, x=x, y=y) if rng.random() < 0.5 else
                            row(C.ARC_IDX, x=x, y=y, alpha=int(rng.integers(1, 41)), f=1))
        ext = list(EXT)
        ext[6:15] = rng.integers(0, 256, 9).tolist()
        ext[15:] = [int(rng.integers(0, 4)), int(rng.integers(0, 3))]
        rows.append(ext)
    return np.array(rows + [EOS])


def turn_at_start(loop: Loop) -> float:
    """DeepCAD's orientation test of a loop (``Loop.reorder``): the cross product of the last
    curve's end direction and the first curve's start direction; the loop is reversed if <= 0."""
    return float(cross2(loop.curves[-1].direction(from_start=False), loop.curves[0].direction()))


def reversed_loop_rows(rows: np.ndarray) -> np.ndarray:
    """The curve rows of a loop without circles (SOL excluded), traversed the other way from the
    same start point: curve j (from end point j-1 to end point j) becomes curve n-1-j, from end
    point j to end point j-1, with its arc flag flipped."""
    out = rows[::-1].copy()
    out[:, 1:3] = np.roll(rows[:, 1:3], 1, axis=0)[::-1]
    arcs = out[:, 0] == C.ARC_IDX
    out[arcs, 4] = 1 - out[arcs, 4]
    return out


# Decoding is idempotent except on a loop whose orientation test ties (turn_at_start == 0 at the
# leftmost start vertex: collinear directions there, e.g. a zero-area loop of collinear points). DeepCAD
# reverses a loop when the test is <= 0, and a reversed tied loop ties again, so each decoding
# reverses it once more: its canonical form alternates between the two orientations, in
# DeepCAD's own cadlib (f7b3507) as in cadrecon, and cadrecon keeps that for DeepCAD's codes.
# The property: decoding a canonical vector gives it back, except that tied loops (only those)
# may come back reversed. Seed 19754: a loop (116, 100) -> (117, 100) -> (118, 100) whose rows
# come back as 117, 118, 116 after 118, 117, 116.
@example(seed=19754)
@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_decoding_canonicalizes_simple_programs_idempotently(seed):
    vec = simple_program(seed)
    try:
        canonical = CADSequence.from_vector(vec).to_vector()
    except LimitExceeded:
        return
    decoded = CADSequence.from_vector(canonical)
    again = decoded.to_vector()
    assert again.shape == canonical.shape
    expected, row = canonical.copy(), 0
    for extrude in decoded.extrudes:
        for loop in extrude.profile.loops:
            first, end = row + 1, row + 1 + len(loop.curves)  # after the loop's SOL
            if not np.array_equal(again[first:end], canonical[first:end]):
                assert len(loop.curves) > 1 and not any(isinstance(c, Circle) for c in loop.curves)
                scale = np.linalg.norm(loop.curves[-1].direction(from_start=False)) * np.linalg.norm(
                    loop.curves[0].direction())
                assert abs(turn_at_start(loop)) <= 1e-9 * scale, "an untied loop changed orientation"
                expected[first:end] = reversed_loop_rows(canonical[first:end])
            row = end
        row += 1  # the Ext row
    np.testing.assert_array_equal(again, expected)


@requires_deepcad
def test_only_quantized_sequences_have_a_vector():
    with pytest.raises(ValueError, match="quantized"):
        CADSequence.from_dict(load("00000061")).normalized().to_vector()
