"""DeepCAD's files read and written as DeepCAD does: cad_json, cad_vec h5, result folders, the split
file, ids; and ``cadrecon cad vectorize`` over the fixtures."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from cadrecon.cad import constants as C
from cadrecon.cad.cli import vectorize
from cadrecon.cad.deepcad_io import (
    cut_at_eos,
    deepcad_id,
    id_file_name,
    iter_results,
    pad_vector,
    read_cad_json,
    read_cad_vec,
    read_result,
    read_split,
    write_cad_vec,
    write_result,
    write_split,
)
from cadrecon.cad.errors import LimitExceeded, MalformedSource, UnsupportedEntity
from cadrecon.cli import main as cli_main


@pytest.fixture(scope="module")
def reference_vectors(deepcad_fixtures):
    return {p.stem: np.load(p) for p in sorted((deepcad_fixtures / "reference" / "vec").glob("*.npy"))}


def test_ids_are_bucket_slash_model_and_files_are_named_by_the_last_part():
    assert deepcad_id("data/cad_json/0000/00000061.json") == "0000/00000061"
    assert deepcad_id("/x/cad_vec/0012/00120004.h5") == "0012/00120004"
    assert deepcad_id("loose/model.json") == "model"
    assert id_file_name("0000/00000061") == "00000061" and id_file_name("00000061") == "00000061"


def test_padding_and_cutting_at_eos(reference_vectors):
    vec = reference_vectors["00000061"]
    padded = pad_vector(vec)
    assert padded.shape == (C.MAX_TOTAL_LEN, C.ROW_WIDTH) and padded.dtype == vec.dtype
    assert (padded[len(vec):] == C.EOS_VEC).all()
    np.testing.assert_array_equal(cut_at_eos(padded), vec)
    np.testing.assert_array_equal(cut_at_eos(padded, keep_eos=False), vec[:-1])
    np.testing.assert_array_equal(cut_at_eos(vec[:-1]), vec[:-1])  # no EOS: whole
    with pytest.raises(LimitExceeded):
        pad_vector(np.tile(vec, (8, 1)))


def test_cad_vec_h5_round_trip_is_json2vecs_format(tmp_path, reference_vectors):
    vec = reference_vectors["00000070"]
    path = tmp_path / "cad_vec" / "0000" / "00000070.h5"
    write_cad_vec(path, vec)
    with h5py.File(path, "r") as fp:
        assert list(fp.keys()) == ["vec"]
        assert fp["vec"].dtype == np.int64 and fp["vec"].shape == vec.shape
    np.testing.assert_array_equal(read_cad_vec(path), vec)


def test_bad_h5_files_name_themselves(tmp_path):
    with h5py.File(tmp_path / "other.h5", "w") as fp:
        fp.create_dataset("points", data=np.zeros((3, 3)))
    with pytest.raises(MalformedSource, match="other.h5.*no dataset 'vec'"):
        read_cad_vec(tmp_path / "other.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(MalformedSource, match="junk.h5"):
        read_cad_vec(tmp_path / "junk.h5")


def test_result_folders_read_as_deepcads_evaluation_reads_them(deepcad_fixtures, reference_vectors):
    results = list(iter_results(deepcad_fixtures / "eval" / "exact"))
    assert [data_id for data_id, _, _ in results] == sorted(reference_vectors)
    for data_id, out_vec, gt_vec in results:
        assert out_vec.dtype == gt_vec.dtype == np.int64
        np.testing.assert_array_equal(gt_vec, cut_at_eos(reference_vectors[data_id], keep_eos=False))
        np.testing.assert_array_equal(out_vec, gt_vec)
    noisy = dict((i, (o, g)) for i, o, g in iter_results(deepcad_fixtures / "eval" / "noisy"))
    assert all(o.shape == g.shape for o, g in noisy.values())
    assert any((o != g).any() for o, g in noisy.values())


def test_write_result_cuts_both_vectors_before_the_gts_first_eos(tmp_path, reference_vectors):
    gt = pad_vector(reference_vectors["00000061"])
    prediction = pad_vector(reference_vectors["00000070"])  # longer than the GT: cut to its length
    path = write_result(tmp_path, "0000/00000061", prediction, gt)
    assert path.name == "00000061_vec.h5"
    out_vec, gt_vec = read_result(path)
    assert gt_vec.shape == out_vec.shape == (len(reference_vectors["00000061"]) - 1, C.ROW_WIDTH)
    np.testing.assert_array_equal(out_vec, prediction[:len(gt_vec)])
    assert [i for i, _, _ in iter_results(tmp_path)] == ["00000061"]


def test_split_file_round_trip_and_errors(tmp_path):
    split = {"train": ["0000/00000007", "0000/00000061"], "validation": ["0000/00000070"], "test": []}
    write_split(tmp_path / "train_val_test_split.json", split)
    assert json.loads((tmp_path / "train_val_test_split.json").read_text()) == split
    assert read_split(tmp_path / "train_val_test_split.json") == split
    (tmp_path / "extra.json").write_text(json.dumps({**split, "statistic": {"train": 2}}))
    assert read_split(tmp_path / "extra.json") == split
    (tmp_path / "partial.json").write_text(json.dumps({"train": []}))
    with pytest.raises(MalformedSource, match="partial.json.*validation"):
        read_split(tmp_path / "partial.json")
    (tmp_path / "numbers.json").write_text(json.dumps({"train": [1], "validation": [], "test": []}))
    with pytest.raises(MalformedSource, match="train"):
        read_split(tmp_path / "numbers.json")


def test_cad_json_errors_name_the_file(tmp_path, deepcad_fixtures):
    (tmp_path / "broken.json").write_text("{not json")
    (tmp_path / "list.json").write_text("[]")
    data = json.loads((deepcad_fixtures / "cad_json" / "0000" / "00000007.json").read_text())
    for entity in data["entities"].values():
        if entity["type"] == "ExtrudeFeature":
            entity["extent_type"] = "UpToFaceFeatureExtentType"
    (tmp_path / "upto.json").write_text(json.dumps(data))
    for name, error in (("broken.json", MalformedSource), ("list.json", MalformedSource),
                        ("missing.json", MalformedSource), ("upto.json", UnsupportedEntity)):
        with pytest.raises(error) as info:
            read_cad_json(tmp_path / name)
        assert str(info.value).startswith(str(tmp_path / name) + ": ")
    with pytest.raises(LimitExceeded) as info:
        read_cad_json(deepcad_fixtures / "cad_json" / "0000" / "00000137.json").normalized().quantized().to_vector()
    assert "00000137.json" in str(info.value)


def test_vectorize_writes_deepcads_vectors_and_a_report(tmp_path, deepcad_fixtures, reference_vectors):
    bad = tmp_path / "in" / "0001" / "00010001.json"
    bad.parent.mkdir(parents=True)
    bad.write_text("{")
    out = tmp_path / "out"
    report = vectorize([str(deepcad_fixtures / "cad_json"), str(bad)], str(out))
    assert json.loads((out / "report.json").read_text()) == report
    assert len(report) == 25
    statuses = {i: entry["status"] for i, entry in report.items()}
    assert sorted(i for i, s in statuses.items() if s != "ok") == [
        "0000/00000076", "0000/00000137", "0000/00000175", "0001/00010001"]
    assert statuses["0000/00000137"] == "rejected" and "MAX_N_LOOPS" in report["0000/00000137"]["reason"]
    assert report["0000/00000076"]["error"] == "EmptyProgram" and statuses["0000/00000076"] == "failed"
    assert report["0001/00010001"]["error"] == "MalformedSource"
    assert all(entry["reason"] is None for entry in report.values() if entry["status"] == "ok")
    written = sorted(p.stem for p in out.glob("*.npy"))
    assert written == sorted(i.split("/")[1] for i, s in statuses.items() if s == "ok") and len(written) == 21
    for data_id, expected in reference_vectors.items():
        vec = np.load(out / f"{data_id}.npy")
        assert vec.dtype == np.int64
        np.testing.assert_array_equal(vec, expected)


def test_vectorize_command_line(tmp_path, deepcad_fixtures, capsys):
    source = deepcad_fixtures / "cad_json" / "0000" / "00000061.json"
    cli_main(["cad", "vectorize", str(source), "-o", str(tmp_path)])
    np.testing.assert_array_equal(np.load(tmp_path / "00000061.npy"),
                                  np.load(deepcad_fixtures / "reference" / "vec" / "00000061.npy"))
    assert "1 ok" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError):
        vectorize([str(tmp_path / "nothing-here")], str(tmp_path))
