"""The cadrille protocol: ``cadrecon eval cadrille`` / ``gt-meshes``, its IoU and unit-cube Chamfer
distance, the test-time metrics, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import trimesh

from cadrecon.cli import main
from cadrecon.metrics.cadrille import program_volume_mesh, to_unit_cube, volumetric_iou

REQUIRED = ("iou_mean", "cd_median", "cd_mean", "invalid_ratio", "n", "n_invalid", "iou", "chamfer")


@pytest.fixture(scope="module")
def gt_meshes(deepcad_fixtures: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("gt_mesh")
    main(["eval", "gt-meshes", "--results", str(deepcad_fixtures / "eval" / "exact"), "-o", str(out)])
    return out


def run_eval(results: Path, gt_mesh: Path, out: Path, *extra: str) -> dict:
    main(["eval", "cadrille", "--results", str(results), "--gt-mesh", str(gt_mesh), "-o", str(out), *extra])
    return json.loads(out.read_text())


def test_exact_predictions_score_iou_one_and_the_sampling_noise(deepcad_fixtures: Path, gt_meshes: Path,
                                                                tmp_path: Path) -> None:
    report = run_eval(deepcad_fixtures / "eval" / "exact", gt_meshes, tmp_path / "exact.json")
    assert all(key in report for key in REQUIRED) and report["protocol"] == "cadrille"
    assert report["n"] == 7 and report["n_invalid"] == 0 and report["invalid_ratio"] == 0.0
    assert all(abs(v - 1.0) < 1e-3 for v in report["iou"].values())
    # the same surface sampled twice at 8192 points: the protocol's noise floor, ~1e-4 in the unit cube
    assert all(0 < v < 5e-4 for v in report["chamfer"].values())
    assert report["cd_median"] == pytest.approx(np.median(list(report["chamfer"].values())))


def test_noisy_predictions_lose_iou_and_count_invalid_shapes_with_reasons(deepcad_fixtures: Path, gt_meshes: Path,
                                                                        tmp_path: Path) -> None:
    report = run_eval(deepcad_fixtures / "eval" / "noisy", gt_meshes, tmp_path / "noisy.json")
    assert 0 < report["n_invalid"] < 7
    assert set(report["invalid_shapes"]) == {k for k, v in report["chamfer"].items() if v is None}
    assert all(reason.startswith("prediction: ") for reason in report["invalid_shapes"].values())
    valid = [v for v in report["iou"].values() if v is not None]
    assert report["iou_mean"] == pytest.approx(np.mean(valid)) and max(valid) < 0.99


def test_bad_gt_meshes_make_their_shape_invalid_and_the_rest_is_evaluated(deepcad_fixtures: Path, gt_meshes: Path,
                                                                          tmp_path: Path) -> None:
    broken = tmp_path / "gt"
    shutil.copytree(gt_meshes, broken)
    (broken / "00000007.stl").unlink()
    (broken / "00000061.stl").write_bytes(b"this is not an STL file\n")
    report = run_eval(deepcad_fixtures / "eval" / "exact", broken, tmp_path / "out.json")
    assert report["n_invalid"] == 2
    assert "00000007.stl does not exist" in report["invalid_shapes"]["00000007"]
    assert "00000061.stl is not a mesh" in report["invalid_shapes"]["00000061"]
    assert all(report["iou"][k] is not None for k in report["iou"] if k not in ("00000007", "00000061"))


@pytest.mark.parametrize("command", ["deepcad", "cadrille"])
@pytest.mark.parametrize("case", ["empty folder", "no out_vec", "no gt folder"])
def test_bad_result_folders_exit_2_naming_the_file(deepcad_fixtures: Path, tmp_path: Path, gt_meshes: Path,
                                                   case: str, command: str, capsys: pytest.CaptureFixture) -> None:
    results = tmp_path / "results"
    results.mkdir()
    gt = gt_meshes
    named = str(results)
    if case == "no out_vec":
        with h5py.File(results / "00000007_vec.h5", "w") as fp:
            fp.create_dataset("gt_vec", data=np.zeros((2, 17), dtype=np.int64))
        named = str(results / "00000007_vec.h5")
    elif case == "no gt folder":
        gt = tmp_path / "missing"
        named = str(gt)
        shutil.copy(deepcad_fixtures / "eval" / "exact" / "00000007_vec.h5", results)
    gt_option = ["--gt-mesh", str(gt)] if command == "cadrille" else ["--gt-pc", str(gt)]
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", command, "--results", str(results), *gt_option])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert named in error and "Traceback" not in error


def test_unit_cube_normalisation_is_cadrilles() -> None:
    box = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    box.apply_translation((10.0, -3.0, 7.0))
    cube = to_unit_cube(box)
    np.testing.assert_allclose(cube.bounds, [[0.0, 0.25, 0.375], [1.0, 0.75, 0.625]], atol=1e-12)


def test_iou_of_open_and_inside_out_meshes_is_as_cadrilles_compute_iou() -> None:
    gt = to_unit_cube(trimesh.creation.box(extents=(1.0, 1.0, 1.0)))
    half = trimesh.creation.box(extents=(1.0, 1.0, 0.5))
    half.apply_translation((0.5, 0.5, 0.25))
    iou, reason = volumetric_iou(gt, half)
    assert iou == pytest.approx(0.5, abs=1e-9) and reason is None
    # split() fills the hole of a box without one side (cadrille's default repair=True) ...
    repaired = gt.copy()
    repaired.update_faces(np.arange(len(repaired.faces)) >= 2)
    assert volumetric_iou(gt, repaired)[0] == pytest.approx(1.0)
    # ... but a part that stays open is left out: no volume, so IoU 0 against a closed GT
    open_box = gt.copy()
    open_box.update_faces(np.arange(len(open_box.faces)) >= 6)  # three sides gone
    assert volumetric_iou(gt, open_box) == (0.0, None)
    # watertight but wound inside out: not a volume, the boolean refuses it and IoU is undefined
    inside_out = gt.copy()
    inside_out.invert()
    iou, reason = volumetric_iou(gt, inside_out)
    assert iou is None and "not all meshes are volumes" in reason.lower()


def test_fine_kernel_mesh_is_a_volume_only_after_merging(deepcad_fixtures: Path) -> None:
    from cadrecon.cad.deepcad_decoding import build_prediction
    from cadrecon.cad.mesh import FINE_TESSELLATION, tessellate

    vec = np.load(deepcad_fixtures / "reference" / "vec" / "00000061.npy")
    assert not tessellate(build_prediction(vec).shape, FINE_TESSELLATION).is_volume
    assert program_volume_mesh(vec).is_volume


def test_test_time_metrics_report_both_protocols(deepcad_fixtures: Path) -> None:
    from cadrecon.cad.deepcad_io import pad_vector
    from cadrecon.cad.pointcloud import read_point_cloud
    from cadrecon.metrics.suite import ProgramMetrics

    ids = ["00000061", "00000131"]
    vecs = [np.load(deepcad_fixtures / "reference" / "vec" / f"{i}.npy") for i in ids]
    points = torch.from_numpy(np.stack([read_point_cloud(deepcad_fixtures / "reference" / "pc_gt" / f"{i}.ply")[:8000]
                                        for i in ids]))
    from cadrecon.cad.pool import WorkerPool

    metrics = ProgramMetrics(prefix="test/", protocols=("deepcad", "cadrille"))
    broken = vecs[1].copy()
    broken[0, 0] = 0  # no SOL first: create_CAD failed
    with WorkerPool(workers=2, timeout_s=30.0) as pool:
        metrics.update([vecs[0], broken], torch.from_numpy(np.stack([pad_vector(v) for v in vecs])),
                       points=points, ids=ids, pool=pool)
    flat = {k: float(v) for k, v in metrics.compute().items()}
    assert flat["test/invalid_ratio"] == 0.5 and flat["test/cadrille_invalid_ratio"] == 0.5
    assert flat["test/cadrille_iou_mean"] == pytest.approx(1.0, abs=1e-3)
    assert flat["test/cadrille_iou_invalid_ratio"] == 0.5 and flat["test/cadrille_cd_median"] < 5e-4
    with pytest.raises(ValueError, match="protocols"):
        ProgramMetrics(protocols=("deepcad", "iou"))


def test_prediction_writer_writes_deepcads_result_files(deepcad_fixtures: Path, tmp_path: Path) -> None:
    from cadrecon.cad.deepcad_io import pad_vector, read_result
    from cadrecon.eval.deepcad import evaluate_results
    from cadrecon.eval.prediction_writer import DeepCADResultWriter

    gts = [np.load(deepcad_fixtures / "reference" / "vec" / f"{i}.npy") for i in ("00000061", "00000131")]
    short = gts[1][:3]  # a prediction that ends (no EOS) before the GT does
    writer = DeepCADResultWriter(str(tmp_path / "results"))
    writer.write_on_batch_end(None, None, {"id": ["0000/00000061", "00000131"], "programs": [gts[0], short]},
                              None, {"cad": torch.from_numpy(np.stack([pad_vector(g) for g in gts]))}, 0)
    out_vec, gt_vec = read_result(tmp_path / "results" / "00000061_vec.h5")
    np.testing.assert_array_equal(out_vec, gts[0][:-1])  # cut before the GT's EOS, as test.py
    np.testing.assert_array_equal(gt_vec, gts[0][:-1])
    out_vec, gt_vec = read_result(tmp_path / "results" / "00000131_vec.h5")
    assert out_vec.shape == gt_vec.shape == (len(gts[1]) - 1, 17)
    np.testing.assert_array_equal(out_vec[3:, 0], 3)  # EOS after the prediction's own rows
    report = evaluate_results(tmp_path / "results", progress=False)
    assert report["n"] == 2 and report["acc_cmd"] < 1.0


class _Part:
    """A stand-in for a trimesh part whose boolean gives a set intersection volume."""

    def __init__(self, volume: float, common: float) -> None:
        self.volume, self.common = volume, common

    def split(self):
        return [self]

    def intersection(self, other):
        return _Part(self.common, self.common)


@pytest.mark.parametrize("common, expected", [(-6.9e-13, (0.0, None)), (0.25, (0.25 / 1.75, None))])
def test_iou_round_off_of_an_empty_intersection_is_zero(common, expected) -> None:
    # measured on a test-time prediction: an empty intersection came back as -6.9e-13, which
    # the IoU metric refused (IoU must be >= 0)
    iou, reason = volumetric_iou(_Part(1.0, common), _Part(1.0, common))
    assert (iou, reason) == (pytest.approx(expected[0]), expected[1])


@pytest.mark.parametrize("common, words", [(float("nan"), "non-finite"), (-0.5, "inside-out")])
def test_iou_of_a_non_finite_or_negative_intersection_is_undefined_with_its_reason(common, words) -> None:
    iou, reason = volumetric_iou(_Part(1.0, common), _Part(1.0, common))
    assert iou is None and words in reason
