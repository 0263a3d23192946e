"""``cadrecon report``: the paper's tables filled from sweep folders equal the runs' JSON, paper
numbers only where asked and labelled, the views plot, and the HTML renders in headless Chromium."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from cadrecon.eval.report import Report, Table, write_report
from cadrecon.eval.report_command import report
from cadrecon.eval.runs import VariantPaths
from cadrecon.eval.tables import TableSpec, TableSpecError
from cadrecon.io import write_json_atomic
from cadrecon.sweep.ablation import load_ablation
from cadrecon.sweep.records import rebuild_summary

METRICS = ("acc_cmd", "acc_param", "cd_mean", "cd_median", "invalid_ratio", "cadrille_iou_mean", "cadrille_cd_median",
           "cadrille_invalid_ratio")


def _fake_sweep(out: Path, tables=("views", "comparison")) -> dict[str, dict]:
    """A sweep folder as ``cadrecon sweep`` leaves it, with made-up metrics (distinct per run)."""
    rng = np.random.default_rng(0)
    metrics = {}
    for table in tables:
        ablation = load_ablation(ROOT / "ablations" / f"{table}.yaml")
        for name in ablation.variants:
            paths = VariantPaths(out / name)
            paths.root.mkdir(parents=True)
            values = {k: float(rng.uniform(0.01, 0.99)) for k in METRICS}
            values["cd_median"] = None if name == "deepcad_mv" else values["cd_median"]  # every shape invalid
            metrics[name] = values
            write_json_atomic(paths.metrics, values)
            write_json_atomic(paths.record, {"variant": name, "status": "done", "trains": True, "source": name})
            paths.config.write_text(f"model:\n  aggregator: attention  # {name}\n")
        rebuild_summary(out, [ablation], "quickstart")
    return metrics


def test_tables_equal_the_runs_json(tmp_path):
    metrics = _fake_sweep(tmp_path / "sweep")
    paths = report([str(tmp_path / "sweep")], str(tmp_path / "report"), paper=False, gallery=0)
    tables = json.loads(paths["json"].read_text())
    assert len(tables) == 2
    for key, table in tables.items():
        for label, row in table["rows"].items():
            if row["variant"] is None:
                assert row["status"] == "paper only" and all(v is None for v in row["values"].values())
                continue
            for metric, value in row["values"].items():
                assert value == metrics[row["variant"]][metric], (key, label, metric)
    md = paths["md"].read_text()
    # the shown cells are the same numbers in the paper's units (fractions, 4 decimals)
    assert f"| {metrics['ours']['acc_cmd']:.4f} | {metrics['ours']['acc_param']:.4f} |" in md
    # other systems' rows always quote the paper, labelled; run rows' paper numbers need --paper
    assert "| Ours | " in md and "| *TripoSR (paper only)* | – | – | *0.7207* | – |" in md
    assert "0.8213" not in md and "· paper" not in md


def test_paper_numbers_alongside_are_labelled(tmp_path):
    _fake_sweep(tmp_path / "sweep", tables=("comparison",))
    paths = report([str(tmp_path / "sweep")], str(tmp_path / "report"), paper=True, gallery=0)
    md = paths["md"].read_text()
    assert "| *Ours · paper* | *0.8213* | *0.7104* | *0.0670* | *0.3020* |" in md
    assert "| *One-2-3-45 (paper only)* | – | – | *0.1736* | – |" in md
    assert md.index("**Image-based Methods**") < md.index("DeepCAD*") < md.index("**Video-based Methods**")
    html = paths["html"].read_text()
    assert "<tr class='paper'><th>Ours · paper</th>" in html


def test_views_table_is_transposed_with_its_plot(tmp_path):
    metrics = _fake_sweep(tmp_path / "sweep", tables=("views",))
    paths = report([str(tmp_path / "sweep")], str(tmp_path / "report"), paper=True, gallery=0)
    md = paths["md"].read_text()
    header = "| | 1 | 2 | 3 | 4 | 5 | 6 | 7 | 8 |"
    assert header in md
    row = "| ACC cmd ↑ | " + " | ".join(f"{metrics[f'views_{k}']['acc_cmd']:.4f}" for k in range(1, 9)) + " |"
    assert row in md
    assert "![" in md and (tmp_path / "report" / "images" / "figure00.png").is_file()
    html = paths["html"].read_text()
    assert "data:image/png;base64," in html and "src='images/" not in html  # self-contained

    from PIL import Image

    plot = Image.open(tmp_path / "report" / "images" / "figure00.png")
    assert plot.size[0] > 600 and np.asarray(plot.convert("L")).min() < 100  # drawn, not empty


def test_missing_and_failed_runs_say_so(tmp_path):
    _fake_sweep(tmp_path / "sweep", tables=("comparison",))
    shutil.rmtree(tmp_path / "sweep" / "deepcad_single")
    write_json_atomic(VariantPaths(tmp_path / "sweep" / "ours_single").record,
               {"variant": "ours_single", "status": "failed", "error": "cadrecon test failed (log: x)\nTraceback"})
    (tmp_path / "sweep" / "ours_single" / "metrics.json").unlink()
    md = report([str(tmp_path / "sweep")], str(tmp_path / "report"), gallery=0)["md"].read_text()
    assert "| DeepCAD* (not run) | – | – | – | – |" in md
    assert "| Ours* (failed) | – | – | – | – |" in md
    assert "| ours_single | failed |" in md and "cadrecon test failed (log: x) |" in md


def test_report_tables_show_percentages_and_cd_times_1000(tmp_path):
    table = Table("Test split", {"model": {"acc_cmd": 0.5, "cd_mean": 0.002}}, columns=["acc_cmd", "cd_mean"])
    md = write_report(Report(title="t", tables=[table]), tmp_path)["md"].read_text()
    assert "| | ACC cmd % ↑ | Mean CD ×10³ ↓ |" in md and "| model | 50.00 | 2.000 |" in md


@pytest.mark.parametrize("section, message", [
    ({"columns": ["acc_cmd"], "rows": [{"label": "a", "variant": "a"}, {"label": "a", "variant": "b"}]}, "unique"),
    ({"columns": ["acc_cmd"], "rows": [{"label": "x", "variant": "a"}], "plot": {"x_label": "n"}}, "not a number"),
    ({"columns": ["acc_cmd"], "rows": [{"label": "a", "paper": {"cd_mean": 0.1}}]}, "not a metric column"),
    ({"columns": ["acc_cmd"], "rows": [{"label": "a"}]}, "neither a variant nor paper"),
    ({"columns": [{"text": "l"}], "rows": [{"label": "a", "variant": "a"}]}, "at least one metric"),
])
def test_bad_table_sections_fail_naming_the_file(section, message):
    with pytest.raises(TableSpecError, match=message) as error:
        TableSpec.from_dict("t", section, "ablations/t.yaml")
    assert "ablations/t.yaml" in str(error.value)


def _screenshot(html: Path, png: Path, profile: Path) -> None:
    subprocess.run([shutil.which("chromium"), "--headless", "--no-sandbox", "--disable-gpu",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    "--no-first-run", f"--user-data-dir={profile}", f"--screenshot={png}",
                    "--window-size=1200,2000", html.resolve().as_uri()],
                   check=True, capture_output=True, timeout=120)


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="headless Chromium not installed (Debian package `chromium`)")
def test_html_renders_in_headless_chromium(tmp_path):
    _fake_sweep(tmp_path / "sweep")
    paths = report([str(tmp_path / "sweep")], str(tmp_path / "report"), paper=True, gallery=0)
    png = tmp_path / "page.png"
    _screenshot(paths["html"], png, tmp_path / "profile")
    from PIL import Image

    page = np.asarray(Image.open(png).convert("L"))  # (2000, 1200)
    assert page.shape == (2000, 1200)
    ink = page < 128
    assert ink.mean() > 0.01, "the page is blank"
    # the tables: many rows of text with ruled cells in the upper part of the page
    rows_with_ink = ink[150:1500].any(axis=1).mean()
    assert rows_with_ink > 0.3, f"only {rows_with_ink:.0%} of the table area has text"
    # the embedded plot is drawn (coloured lines), not a broken-image box
    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    coloured = (np.abs(rgb[..., 0] - rgb[..., 2]) > 60).mean()
    assert coloured > 1e-4, "the plot is not drawn"


def test_gallery_names_the_run_config_it_cannot_use(tmp_path: Path) -> None:
    from cadrecon.eval.gallery import predict_gallery
    from cadrecon.eval.runs import SweepDirError

    config = tmp_path / "config.yaml"
    with pytest.raises(SweepDirError, match=r"config\.yaml does not exist"):
        predict_gallery(config, tmp_path / "last.ckpt", 2)
    config.write_text("model:\n  aggregator: mean\n")  # an override file, not the resolved config
    with pytest.raises(SweepDirError, match=r"config\.yaml is not a resolved run config: no data, trainer section"):
        predict_gallery(config, tmp_path / "last.ckpt", 2)
    config.write_text("model: [unclosed\n")
    with pytest.raises(SweepDirError, match=r"config\.yaml is not valid YAML"):
        predict_gallery(config, tmp_path / "last.ckpt", 2)


def test_a_gallery_item_shows_its_other_renders_between_the_prediction_and_the_gt(tmp_path: Path) -> None:
    from cadrecon.eval.report import GalleryItem

    image = np.full((8, 8, 3), 200, dtype=np.uint8)
    item = GalleryItem(title="synth/1", views=[image], view_captions=["frame 0, w=1.00"], prediction=image,
                       ground_truth=image, others=[("retrieval: synth/7", image), ("retrieval: none", None)])
    paths = write_report(Report(title="t", gallery=[item]), tmp_path)
    md = paths["md"].read_text()
    order = [md.index(label) for label in ("![prediction]", "![retrieval: synth/7]", "retrieval: none: invalid",
                                           "![ground truth]")]
    assert order == sorted(order)
    assert (tmp_path / "images" / "00_other0.png").is_file()
    assert "retrieval: synth/7" in paths["html"].read_text()
