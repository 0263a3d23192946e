"""docs/paper.md stays in step with the code: every config key it names exists, and its table of
trainable parameters is what configs/full.yaml builds (on the meta device, no weights)."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "paper.md"
FULL = ROOT / "configs" / "full.yaml"
KEY = re.compile(r"`((?:model|data|trainer)(?:\.[A-Za-z_][A-Za-z0-9_]*)+)`")


def _arguments(cls) -> set[str]:
    return set(inspect.signature(cls.__init__).parameters) - {"self", "args", "kwargs"}


def _section_classes() -> dict[str, type]:
    import lightning.pytorch as pl

    from cadrecon.data.datamodule import ShardDataModule
    from cadrecon.models.module import CadReconModule

    return {"model": CadReconModule, "data": ShardDataModule, "trainer": pl.Trainer}


def _kwargs_classes() -> dict[str, type]:
    """The classes whose arguments the ``model.*_kwargs`` dicts of configs/full.yaml carry."""
    from cadrecon.models import backbones
    from cadrecon.models.aggregators import AGGREGATORS
    from cadrecon.models.camera_condition import CameraConditionDecoder, CameraConditionEncoder, CameraRayEmbedding
    from cadrecon.models.decoder import SequenceDecoder

    model = yaml.safe_load(FULL.read_text())["model"]
    return {
        "camera_encoder_kwargs": CameraConditionEncoder,
        "camera_decoder_kwargs": CameraConditionDecoder,
        "camera_rays_kwargs": CameraRayEmbedding,
        "decoder_kwargs": SequenceDecoder,
        "aggregator_kwargs": AGGREGATORS.get(model["aggregator"]),
        "backbone_kwargs": backbones.BACKBONES.get(model["backbone"]),
    }


def doc_keys() -> list[str]:
    return sorted(set(KEY.findall(DOC.read_text())))


def test_the_doc_names_config_keys():
    keys = doc_keys()
    assert len(keys) >= 30, keys
    assert {k.split(".")[0] for k in keys} == {"model", "data", "trainer"}


def test_every_config_key_the_doc_names_exists():
    """A key resolves when it is a key of configs/full.yaml, or its first part an argument of the
    section's class and any deeper part an argument of the class that ``*_kwargs`` dict builds."""
    config = yaml.safe_load(FULL.read_text())
    sections, kwargs_classes = _section_classes(), _kwargs_classes()
    missing = []
    for key in doc_keys():
        section, *path = key.split(".")
        node, in_config = config.get(section, {}), True
        for part in path:
            if isinstance(node, dict) and part in node:
                node = node[part]
            else:
                in_config = False
                break
        if in_config:
            continue
        if path[0] not in _arguments(sections[section]):
            missing.append(key)
        elif len(path) == 2 and section == "model":
            owner = kwargs_classes.get(path[0])
            if owner is None or path[1] not in _arguments(owner):
                missing.append(key)
        elif len(path) > 2:
            missing.append(key)
    assert not missing, f"docs/paper.md names config keys that do not exist: {missing}"


def _doc_table_rows() -> dict[str, list[int]]:
    rows = {}
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 8 and re.fullmatch(r"[\d,]+", cells[1]):
            rows[cells[0]] = [int(c.replace(",", "")) for c in (cells[1], *cells[3:])]
    return rows


@pytest.mark.parametrize("label", ["full.yaml: LoRA r=32, qkv/proj/fc1/fc2 of all 72 blocks",
                                   "SFT (finetune: full)"])
def test_the_docs_parameter_counts_are_full_yamls(label):
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import paper_param_counts as bench
    finally:
        sys.path.pop(0)
    rows = _doc_table_rows()
    assert label in rows, sorted(rows)
    overrides = dict(bench.ROWS)[label]
    counts = bench.counts(bench.model_section(FULL), **overrides)
    assert rows[label] == [counts["trainable"], *(counts[p] for p in bench.PARTS)]
