"""``cadrecon cad build``: json (unquantized), .npy and .h5 sources -> files named by id, a report,
seeded surface samples; bad models are recorded and the batch goes on."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cadrecon.cad import constants as C
from cadrecon.cad.cli import build
from cadrecon.cad.deepcad_io import write_cad_vec
from cadrecon.cad.mesh import read_step
from cadrecon.cad.pointcloud import chamfer_distance, read_point_cloud

pytestmark = pytest.mark.slow


def test_build_writes_solids_samples_and_a_report(tmp_path, deepcad_fixtures):
    source = tmp_path / "in"
    (source / "0000").mkdir(parents=True)
    shutil.copy(deepcad_fixtures / "cad_json" / "0000" / "00000061.json", source / "0000")
    shutil.copy(deepcad_fixtures / "cad_json" / "0000" / "00000076.json", source / "0000")  # no extrusion
    reference = np.load(deepcad_fixtures / "reference" / "vec" / "00000061.npy")
    np.save(source / "vector_a.npy", reference)
    write_cad_vec(source / "vector_b.h5", reference)
    np.save(source / "garbage.npy", np.ones((3, 17), dtype=np.int64))
    out = tmp_path / "out"

    report = build([str(source)], str(out), format="step,stl", points=500, seed=3)

    assert json.loads((out / "report.json").read_text()) == report
    assert {i: e["status"] for i, e in report.items()} == {
        "0000/00000061": "ok", "0000/00000076": "failed", "vector_a": "ok", "vector_b": "ok", "garbage": "failed"}
    assert "EmptyProgram" in report["0000/00000076"]["reason"]
    assert "InvalidVector" in report["garbage"]["reason"]
    for name in ("00000061", "vector_a", "vector_b"):
        assert report[name if name != "00000061" else "0000/00000061"]["n_solids"] == 1
        assert not read_step(out / f"{name}.step").IsNull()
        assert (out / f"{name}.stl").stat().st_size > 0
    points = {name: read_point_cloud(out / f"{name}_points.ply") for name in ("00000061", "vector_a", "vector_b")}
    assert all(p.shape == (500, 3) for p in points.values())
    # Same vector, same seed: the same samples; the unquantized solid is close to it.
    np.testing.assert_array_equal(points["vector_a"], points["vector_b"])
    assert chamfer_distance(points["00000061"], points["vector_a"]) < 5e-3
    assert np.abs(points["00000061"]).max() <= C.NORM_FACTOR + 1e-6  # built normalized, like json2pc
    assert not (out / "00000076.step").exists() and not (out / "garbage.step").exists()
