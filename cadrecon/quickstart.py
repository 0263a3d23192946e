"""``cadrecon quickstart``: the whole pipeline on the embedded synthetic benchmark, on one CPU.

1. synthesize programs and build posed multi-view shards (``cadrecon data build --source synth``)
2. train ``configs/quickstart.yaml`` (``cadrecon fit``)
3. test the best checkpoint (ACC_cmd, ACC_param, Chamfer distance, invalid rate; GAD views)
4. score the baseline that always predicts the training set's most common program
5. write ``metrics.json`` and ``report.md`` / ``report.html`` with a few reconstructions

Every step is resumable: rerunning the command reuses finished shards and a finished model.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO_ROOT / "configs" / "quickstart.yaml"
SPLIT_FRACTIONS = (0.8, 0.05, 0.15)
# acc_param_shapes: ACC_param only averages over shapes with a right curve/Ext command, and a
# constant program has few of those; the share says on how many its ACC_param stands
REPORTED = ("acc_cmd", "acc_param", "acc_param_shapes", "cd_mean", "cd_median", "invalid_ratio")

log = logging.getLogger("cadrecon.quickstart")


def _step(index: int, total: int, text: str) -> None:
    print(f"\n[{index}/{total}] {text}", file=sys.stderr, flush=True)


def split_samples(shards: Path, split: str, frames: Optional[List[int]] = ()) -> Iterator[Any]:
    """Every sample of ``split`` in shard order, decoding only ``frames`` (None: all of them)."""
    from cadrecon.data.reading import SplitShards, decode_sample, iter_tar_samples

    for path in SplitShards.from_manifest(shards, split).paths:
        for raw in iter_tar_samples(path):
            yield decode_sample(raw, frames=None if frames is None else list(frames))


def most_common_program(shards: Path) -> np.ndarray:
    """The training split's most frequent program (the baseline's constant prediction)."""
    counts: Counter = Counter()
    first: Dict[bytes, np.ndarray] = {}
    for sample in split_samples(shards, "train"):
        key = sample.cad.astype(np.int16).tobytes()
        counts[key] += 1
        first.setdefault(key, sample.cad)
    if not counts:
        raise ValueError(f"no training samples in {shards}")
    return first[counts.most_common(1)[0][0]]


def score_constant_program(shards: Path, program: np.ndarray, workers: int, seed: int) -> Dict[str, Any]:
    """Metrics of predicting ``program`` for every test sample, by the same protocol as the model."""
    import torch

    from cadrecon.cad.deepcad_io import pad_vector
    from cadrecon.metrics.suite import ProgramMetrics, finite_or_none

    metrics = ProgramMetrics(geometry=True, workers=workers, seed=seed)
    try:
        for sample in split_samples(shards, "test"):
            metrics.update([program], torch.from_numpy(pad_vector(sample.cad))[None],
                           points=torch.from_numpy(sample.points)[None], ids=[sample.id])
        values = metrics.compute_flat()
    finally:
        metrics.close()
    return {k: finite_or_none(float(v)) for k, v in values.items()}


def gallery(cli, shards: Path, n_items: int, checkpoint: str) -> List[Any]:
    """Predictions for the first test samples, rendered beside their input views."""
    from cadrecon.eval.report import GalleryItem
    from cadrecon.eval.visualize import render_program

    predictions = cli.trainer.predict(cli.model, datamodule=cli.datamodule, ckpt_path=checkpoint)
    by_id = {}
    for batch in predictions:
        for i, sample_id in enumerate(batch["id"]):
            by_id[sample_id] = (batch["programs"][i], batch["view_index"][i].tolist(),
                                batch["view_weights"][i].tolist())
    items = []
    for sample in split_samples(shards, "test", frames=None):
        if len(items) == n_items:
            break
        if sample.id not in by_id:
            continue
        program, views, weights = by_id[sample.id]
        views = [v for v in views if v >= 0]
        # both solids from the first input camera, so any misalignment is visible
        camera = (sample.intrinsics[views[0]], sample.extrinsics[views[0]])
        size = sample.images.shape[1:3]
        items.append(GalleryItem(
            title=sample.id,
            views=[sample.images[v] for v in views],
            view_captions=[f"frame {v}, w={w:.2f}" for v, w in zip(views, weights)],
            prediction=render_program(program, *camera, size),
            ground_truth=render_program(sample.cad, *camera, size),
            caption=f"{len(program)} predicted rows vs {len(sample.cad)} in the GT program"))
    return items


def quickstart(out: str = "runs/quickstart", models: int = 1000, seed: int = 0, config: Optional[str] = None,
               workers: int = 2, max_steps: Optional[int] = None, gallery_items: int = 6) -> Dict[str, Any]:
    """Run the five steps; returns the content of ``metrics.json``."""
    from cadrecon.cli import run_group
    from cadrecon.errors import check_output_dir, strict_json_value
    from cadrecon.eval.report import Report, Table, write_report
    from cadrecon.train import resume_checkpoint, run_lightning_cli

    config_path = Path(config) if config else DEFAULT_CONFIG
    if not config_path.is_file():
        raise FileNotFoundError(f"quickstart config not found: {config_path} (pass --config)")
    out = check_output_dir(out)
    shards, train_dir = out / "shards", out / "train"
    started = time.time()

    _step(1, 5, f"synthesizing {models} programs and rendering 36 posed views each -> {shards}")
    run_group("data", ["build", "--source", "synth", "-n", str(models), "--seed", str(seed),
                       "--preset", "quickstart", "--views", "36", "--size", "112",
                       # a test split of ~150 models: the margin over the baseline is then not noise
                       "--split-fractions", *map(str, SPLIT_FRACTIONS),
                       "--workers", str(workers), "-o", str(shards)])

    _step(2, 5, f"training {config_path.name} -> {train_dir}")
    overrides = [f"--data.root={shards}", f"--trainer.default_root_dir={train_dir}",
                 f"--trainer.logger.init_args.save_dir={train_dir}", f"--checkpoint.dirpath={train_dir / 'checkpoints'}",
                 f"--seed_everything={seed}"]
    if max_steps is not None:
        overrides.append(f"--trainer.max_steps={max_steps}")
    cli = run_lightning_cli(["-c", str(config_path), *overrides], run=False)
    # an interrupted quickstart continues from its newest loadable checkpoint
    cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=resume_checkpoint(cli.trainer))

    checkpoints = cli.trainer.checkpoint_callback
    # the best validated checkpoint; the last one when training stopped before any validation
    chosen = checkpoints.best_model_path or checkpoints.last_model_path
    _step(3, 5, f"testing {Path(chosen).name} on the test split (8 views chosen by GAD)")
    tested = cli.trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=chosen)[0]
    model_metrics = {k.split("/", 1)[-1]: (None if v != v else float(v)) for k, v in tested.items()}

    _step(4, 5, "scoring the baseline: the training set's most common program for every test model")
    baseline = score_constant_program(shards, most_common_program(shards), workers, seed)

    _step(5, 5, f"writing {out / 'metrics.json'} and the report")
    result = {"model": {k: model_metrics.get(k) for k in REPORTED},
              "baseline": {k: baseline.get(k) for k in REPORTED},
              "details": {"model": model_metrics, "baseline": baseline,
                          "models": models, "seed": seed, "config": str(config_path),
                          "wall_s": round(time.time() - started, 1)}}
    (out / "metrics.json").write_text(json.dumps(strict_json_value(result), indent=2, allow_nan=False))
    manifest = json.loads((shards / "manifest.json").read_text())
    report = Report(
        title="cadrecon quickstart: synthetic benchmark",
        intro=(f"{sum(manifest['counts'].values())} synthetic models (seed {seed}), 36 posed 112 px views "
               f"each; a toy-size VGGT-CAD trained from scratch on one CPU ({config_path.name}). "
               "These numbers measure the pipeline on toy data, not the paper's setting."),
        tables=[Table("Test split", {"VGGT-CAD (quickstart)": result["details"]["model"],
                                     "Most common training program": result["details"]["baseline"]},
                      columns=REPORTED)],
        gallery=gallery(cli, shards, gallery_items, chosen),
        appendix={"Configuration": config_path.read_text()})
    paths = write_report(report, out)
    print(json.dumps({k: result[k] for k in ("model", "baseline")}, indent=2))
    print(f"report: {paths['html']}  ({result['details']['wall_s']} s)", file=sys.stderr)
    return result


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(prog="cadrecon quickstart", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/quickstart", help="output folder (default: runs/quickstart)")
    parser.add_argument("--models", type=int, default=1000, help="synthetic models to build")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default=None, help=f"training config (default: {DEFAULT_CONFIG})")
    parser.add_argument("--workers", type=int, default=2, help="processes for building and scoring solids")
    parser.add_argument("--max-steps", type=int, default=None, help="override the config's training steps")
    options = parser.parse_args(argv)
    quickstart(options.out, options.models, options.seed, options.config, options.workers, options.max_steps)
