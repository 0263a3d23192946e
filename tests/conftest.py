"""Shared test fixtures: paths to the reference data beside the project (../shared/fixtures)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "fixtures"
DEEPCAD = FIXTURES / "deepcad"
VGGT = FIXTURES / "vggt"


@pytest.fixture(scope="session")
def deepcad_fixtures() -> Path:
    if not DEEPCAD.is_dir():
        pytest.fail(f"reference fixtures missing: {DEEPCAD} (../shared must sit beside the project)")
    return DEEPCAD


@pytest.fixture(scope="session")
def vggt_fixtures() -> Path:
    if not VGGT.is_dir():
        pytest.fail(f"reference fixtures missing: {VGGT} (../shared must sit beside the project)")
    return VGGT


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory) -> Path:
    """A small synthetic benchmark (24 models, 8 views of 56 px) shared by the tests that train."""
    from cadrecon.cli import run_group

    out = tmp_path_factory.mktemp("tiny_shards")
    run_group("data", ["build", "--source", "synth", "-n", "24", "--seed", "0", "--views", "8",
                       "--size", "56", "--workers", "2", "--shard-size", "6",
                       "--split-fractions", "0.6", "0.2", "0.2", "--no-progress", "-o", str(out)])
    return out
