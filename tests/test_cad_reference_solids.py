"""The solids of the reference models against DeepCAD's own point clouds.

For each of the 7 reference models, both the unquantized JSON solid (DeepCAD's json2pc path) and
the solid of the reference vector (``vec2CADsolid``) are tessellated with the evaluation protocol
(linear deflection 0.9, angular 0.5 rad) and sampled (seeded). DeepCAD's Chamfer distance to
``reference/pc_gt`` (8096 points from the JSON solid) must be at most 1e-3 with 8096 samples, and
to ``reference/pc_vec`` (2000 points from the vector solid) at most 2.5e-3 with 2000 samples:
within sampling noise (two independent 2000-point samples of one surface give about 1e-3).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import DEEPCAD, requires_deepcad

from cadrecon.cad import constants as C
from cadrecon.cad.deepcad_io import read_cad_json
from cadrecon.cad.kernel import build_solid
from cadrecon.cad.mesh import sample_surface
from cadrecon.cad.pointcloud import chamfer_distance, read_point_cloud
from cadrecon.cad.sequence import CADSequence

pytestmark = [pytest.mark.slow, requires_deepcad]

REFERENCE_IDS = sorted(p.stem for p in (DEEPCAD / "reference" / "vec").glob("*.npy"))
MAX_CD_GT = 1e-3  # against reference/pc_gt, 8096 points each side
MAX_CD_VEC = 2.5e-3  # against reference/pc_vec, 2000 points each side
SEED = 0


def json_program(data_id: str):
    return read_cad_json(DEEPCAD / "cad_json" / "0000" / f"{data_id}.json").normalized().to_geometry()


def vector_program(data_id: str):
    return CADSequence.from_vector(np.load(DEEPCAD / "reference" / "vec" / f"{data_id}.npy")).to_geometry()


def reference_distances(program, data_id: str) -> tuple[float, float]:
    """(CD to pc_gt with 8096 samples, CD to pc_vec with 2000 samples) of the program's solid."""
    shape = build_solid(program).shape
    gt = read_point_cloud(DEEPCAD / "reference" / "pc_gt" / f"{data_id}.ply")
    from_vector = read_point_cloud(DEEPCAD / "reference" / "pc_vec" / f"{data_id}.ply")
    assert len(gt) == C.N_POINTS_GT and len(from_vector) == C.N_POINTS_EVAL
    return (chamfer_distance(sample_surface(shape, C.N_POINTS_GT, SEED), gt),
            chamfer_distance(sample_surface(shape, C.N_POINTS_EVAL, SEED), from_vector))


@pytest.mark.parametrize("path", ["json", "vector"])
@pytest.mark.parametrize("data_id", REFERENCE_IDS)
def test_solid_matches_deepcads_point_clouds(data_id, path):
    program = json_program(data_id) if path == "json" else vector_program(data_id)
    cd_gt, cd_vec = reference_distances(program, data_id)
    assert cd_gt <= MAX_CD_GT, f"{data_id} ({path}): CD to pc_gt {cd_gt:.2e}"
    assert cd_vec <= MAX_CD_VEC, f"{data_id} ({path}): CD to pc_vec {cd_vec:.2e}"


def test_a_mirrored_solid_is_caught():
    """The bound separates: the reference L-shaped model with its sketch y axis flipped fails it."""
    program = [replace(e, plane=replace(e.plane, y_axis=-e.plane.y_axis)) for e in json_program("00000061")]
    cd_gt, _ = reference_distances(program, "00000061")
    assert cd_gt > 10 * MAX_CD_GT
