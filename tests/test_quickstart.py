"""``cadrecon quickstart`` end to end at a few models and steps: shards, training, test,
baseline, metrics.json and the report; a rerun resumes instead of starting over."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import DEEPCAD, requires_deepcad


@requires_deepcad
@pytest.mark.slow
def test_quickstart_writes_metrics_and_report_then_resumes(tmp_path: Path) -> None:
    from cadrecon.metrics.keys import SUMMARY_KEYS
    from cadrecon.quickstart import quickstart

    out = tmp_path / "quickstart"
    cad_json = DEEPCAD / "cad_json"
    result = quickstart(str(out), models=40, seed=0, workers=2, max_steps=3, gallery_items=2,
                        deepcad_json=str(cad_json))
    written = json.loads((out / "metrics.json").read_text())
    assert written == json.loads(json.dumps(result))
    assert list(written["model"]) == list(SUMMARY_KEYS)
    assert set(SUMMARY_KEYS) == set(written["baseline"]) == set(written["retrieval"])
    for scores in (written["model"], written["baseline"], written["retrieval"]):
        assert 0.0 <= scores["acc_cmd"] <= 1.0 and 0.0 <= scores["invalid_ratio"] <= 1.0
        assert 0.0 <= scores["cadrille_invalid_ratio"] <= 1.0  # both protocols
    # the constant prediction and the retrieved ones are training programs: they always build
    assert written["baseline"]["invalid_ratio"] == 0.0 == written["retrieval"]["invalid_ratio"]
    manifest = json.loads((out / "shards" / "manifest.json").read_text())
    retrieved = written["details"]["retrieved_ids"]  # test id -> the training model retrieved
    assert len(retrieved) == manifest["counts"]["test"] and not set(retrieved) & set(retrieved.values())
    assert sum(manifest["counts"].values()) == 40 and manifest["counts"]["test"] > 0
    # the same checkpoint and baselines on the real DeepCAD models, in their own folder
    assert set(written["deepcad"]) == {"model", "baseline", "retrieval"}
    real = json.loads((out / "deepcad_shards" / "manifest.json").read_text())
    assert real["counts"]["test"] == sum(real["counts"].values()) > 0
    assert written["deepcad"]["baseline"]["invalid_ratio"] == 0.0
    synthetic_test = json.loads(next((out / "train").rglob("test_metrics.json")).read_text())
    assert synthetic_test["acc_cmd"] == written["model"]["acc_cmd"]  # not overwritten by the DeepCAD test
    report = (out / "report.md").read_text()
    assert "Most common training program" in report and "Nearest training model" in report
    assert "## Reconstructions" in report and "cadrille IoU" in report
    assert (out / "report.html").stat().st_size > 0

    shards = sorted(p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar"))
    again = quickstart(str(out), models=40, seed=0, workers=2, max_steps=3, gallery_items=0)
    assert sorted(p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar")) == shards
    assert again["model"] == result["model"]  # the same checkpoint, tested again
