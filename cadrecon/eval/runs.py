"""The folder a sweep writes (``cadrecon sweep``) and reading it back (``cadrecon report``)::

    DIR/sweep.json                  the tables swept into DIR and a summary of every variant
    DIR/<variant>/config.yaml       the resolved config the variant was tested with
    DIR/<variant>/fit.yaml          the resolved training config (variants that train)
    DIR/<variant>/run.json          status, checkpoint, where the checkpoint came from, times, error
    DIR/<variant>/metrics.json      the test metrics (+ parameter counts), once finished
    DIR/<variant>/checkpoints/      best.ckpt and last.ckpt of a variant that trains
    DIR/<variant>/test/             the test run's own output (its test_metrics.json)
    DIR/<variant>/fit.log, test.log the commands' output

Per-variant files are the truth (each variant's task writes only its own folder, so cluster
tasks never race); ``sweep.json`` is rebuilt from them after every sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cadrecon.io import DocumentError, read_json

SWEEP_FILE = "sweep.json"


class SweepDirError(DocumentError):
    """A sweep folder or one of its files is missing or unreadable; the message names it."""


@dataclass(frozen=True)
class VariantPaths:
    """Where one variant's files live."""

    root: Path

    @property
    def name(self) -> str:
        return self.root.name

    config = property(lambda self: self.root / "config.yaml")
    fit_config = property(lambda self: self.root / "fit.yaml")
    record = property(lambda self: self.root / "run.json")
    metrics = property(lambda self: self.root / "metrics.json")
    checkpoints = property(lambda self: self.root / "checkpoints")
    test_dir = property(lambda self: self.root / "test")
    fit_log = property(lambda self: self.root / "fit.log")
    test_log = property(lambda self: self.root / "test.log")


def read_run_json(path: Path) -> dict[str, Any]:
    """A sweep's JSON file (sweep.json, run.json, metrics.json); SweepDirError naming it otherwise."""
    return read_json(path, error=SweepDirError)


def variant_dirs(sweep_dir: Path) -> dict[str, VariantPaths]:
    """Every variant folder of ``sweep_dir`` (one holding a run.json), by name."""
    return {p.name: VariantPaths(p) for p in sorted(Path(sweep_dir).iterdir()) if (p / "run.json").is_file()}


def load_sweep(sweep_dir: str | Path) -> dict[str, Any]:
    """``{"tables": {name: table section}, "variants": {name: record + "metrics" + "config"}}``.

    Records and metrics come from the variant folders, so a report is current even while
    cluster tasks are still finishing; ``config`` is the resolved config.yaml's text.
    """
    sweep_dir = Path(sweep_dir)
    summary = read_run_json(sweep_dir / SWEEP_FILE)
    variants = {}
    for name, paths in variant_dirs(sweep_dir).items():
        record = read_run_json(paths.record)
        record["metrics"] = read_run_json(paths.metrics) if paths.metrics.is_file() else {}
        record["config"] = paths.config.read_text() if paths.config.is_file() else ""
        variants[name] = record
    tables = summary.get("tables")
    if not isinstance(tables, dict):
        raise SweepDirError(f"{sweep_dir / SWEEP_FILE} has no 'tables' mapping")
    return {"tables": tables, "variants": variants}
