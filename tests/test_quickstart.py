"""``cadrecon quickstart`` end to end at a few models and steps: shards, training, test,
baseline, metrics.json and the report; a rerun resumes instead of starting over."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.mark.slow
def test_quickstart_writes_metrics_and_report_then_resumes(tmp_path: Path) -> None:
    from cadrecon.quickstart import REPORTED, quickstart

    out = tmp_path / "quickstart"
    result = quickstart(str(out), models=40, seed=0, workers=2, max_steps=3, gallery_items=2)
    written = json.loads((out / "metrics.json").read_text())
    assert written == json.loads(json.dumps(result))
    assert set(written["model"]) == set(REPORTED) == set(written["baseline"])
    for scores in (written["model"], written["baseline"]):
        assert 0.0 <= scores["acc_cmd"] <= 1.0 and 0.0 <= scores["invalid_ratio"] <= 1.0
        assert 0.0 <= scores["cadrille_invalid_ratio"] <= 1.0  # both protocols
    # the constant prediction is a training program: it always builds
    assert written["baseline"]["invalid_ratio"] == 0.0
    manifest = json.loads((out / "shards" / "manifest.json").read_text())
    assert sum(manifest["counts"].values()) == 40 and manifest["counts"]["test"] > 0
    report = (out / "report.md").read_text()
    assert "Most common training program" in report and "## Reconstructions" in report
    assert "cadrille IoU" in report
    assert (out / "report.html").stat().st_size > 0

    shards = sorted(p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar"))
    again = quickstart(str(out), models=40, seed=0, workers=2, max_steps=3, gallery_items=0)
    assert sorted(p.stat().st_mtime_ns for p in (out / "shards").glob("*.tar")) == shards
    assert again["model"] == result["model"]  # the same checkpoint, tested again
