"""What a sweep folder records of its variants (layout: :mod:`cadrecon.eval.runs`): each variant's
``run.json`` and config files, the checkpoint a fit left, a finished variant of equal
fingerprint, and ``DIR/sweep.json`` rebuilt from them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from cadrecon.eval.runs import SWEEP_FILE, VariantPaths, read_run_json, variant_dirs
from cadrecon.io import write_json_atomic
from cadrecon.sweep.ablation import Ablation


def dump_config(config: Mapping[str, Any]) -> str:
    """A variant's config as the YAML file ``cadrecon fit -c`` / ``cadrecon test -c`` reads."""
    return yaml.safe_dump(dict(config), sort_keys=False)


def read_record(paths: VariantPaths) -> dict[str, Any]:
    """A variant's ``run.json`` (empty before its first run)."""
    return read_run_json(paths.record) if paths.record.is_file() else {}


def checkpoint_in(directory: Path) -> Path | None:
    """The checkpoint a finished training leaves: the best by the monitored metric, else the last
    (a run too short to validate has no best)."""
    for name in ("best.ckpt", "last.ckpt"):
        if (directory / name).is_file():
            return directory / name
    return None


def find_finished(out: Path, key: str, value: str, exclude: str) -> VariantPaths | None:
    """Another variant folder of ``out`` whose record has ``key == value`` and that finished it."""
    for name, paths in variant_dirs(out).items():
        record = read_record(paths)
        if name == exclude or record.get(key) != value:
            continue
        if key == "fit_fingerprint" and record.get("checkpoint") and Path(record["checkpoint"]).is_file():
            return paths
        if key == "test_fingerprint" and paths.metrics.is_file():
            return paths
    return None


def rebuild_summary(out: Path, ablations: Sequence[Ablation] = (), scale: str | None = None) -> dict[str, Any]:
    """DIR/sweep.json from the variant folders, keeping the tables of earlier sweeps into DIR."""
    summary_path = out / SWEEP_FILE
    summary = read_run_json(summary_path) if summary_path.is_file() else {"tables": {}}
    for ablation in ablations:
        summary["tables"][ablation.name] = {**ablation.table.to_dict(), "ablation": str(ablation.path.resolve()),
                                            "scale": scale, "gallery": ablation.gallery}
    variants = {}
    for name, paths in variant_dirs(out).items():
        record = read_record(paths)
        record["metrics"] = read_run_json(paths.metrics) if paths.metrics.is_file() else None
        variants[name] = record
    summary["variants"] = variants
    write_json_atomic(summary_path, summary, sort_keys=True)
    return summary
