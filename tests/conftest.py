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
