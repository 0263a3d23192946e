"""benchmarks/probe_features.py: the ridge probe recovers a linear target and gets nothing from
noise; the script runs end to end on the tiny shards."""

from __future__ import annotations

import importlib.util
import re
import sys

import numpy as np
import pytest
from conftest import ROOT


@pytest.fixture(scope="module")
def probe():
    spec = importlib.util.spec_from_file_location("probe_features", ROOT / "benchmarks" / "probe_features.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_the_ridge_probe_recovers_a_linear_target_and_gets_nothing_from_noise(probe) -> None:
    rng = np.random.default_rng(0)
    n = 200
    folds = probe.fold_indices(n)
    assert sorted(np.concatenate(folds).tolist()) == list(range(n))
    features = rng.normal(size=(n, 40)) * rng.uniform(0.1, 10.0, size=40)  # columns of any scale
    targets = np.column_stack([features @ rng.normal(size=40) + 3.0, features[:, :3].sum(1) - 1.0])
    constant = probe.probe_errors(None, targets, folds)
    linear = probe.probe_errors(features, targets, folds)
    assert (linear < 0.01 * constant).all(), (linear, constant)
    # wider than the training folds (the dual side of the SVD) and pure noise: the constant's error
    noise = rng.normal(size=(n, 600))
    assert np.allclose(probe.probe_errors(noise, targets, folds), constant, rtol=0.1)
    # a constant feature column is the constant predictor
    assert np.allclose(probe.probe_errors(np.ones((n, 3)), targets, folds), constant)


def test_targets_are_the_bounding_box_proportions_centre_and_size(probe) -> None:
    corners = np.array([[x, y, z] for x in (0.0, 2.0) for y in (1.0, 2.0) for z in (0.0, 0.5)])
    assert np.allclose(probe.geometry_targets(corners), [0.5, 0.25, 1.0, 1.5, 0.25, 2.0])
    assert probe.even_frames(36, 8) == [0, 4, 9, 13, 18, 22, 27, 31]


def test_main_runs_end_to_end_on_the_tiny_shards(probe, tiny_shards, tmp_path, capsys) -> None:
    out = tmp_path / "probe.md"
    assert probe.main(["--shards", str(tiny_shards), "--samples", "10", "--views", "4",
                       "--prior", "cadrecon:quickstart", "--random-init", "--pooling", "mean", "grid2", "full",
                       "--out", str(out)]) == 0
    table = out.read_text()
    assert table.strip() == capsys.readouterr().out.strip()
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| features")]
    names = [row.split(" | ")[0] for row in rows]
    assert sum(name.startswith("| prior cadrecon:quickstart") for name in names) == 3
    assert sum(name.startswith("| random init") for name in names) == 3
    assert any("thumbnails" in name for name in names) and names[-1].startswith("| constant")
    for row in rows:
        values = [float(v) for v in re.findall(r"\| (-?[0-9.]+)(?= \|)", row)]
        assert len(values) == len(probe.TARGETS) + 1 and np.isfinite(values).all(), row
    assert rows[-1].endswith("| 1.00 |")
