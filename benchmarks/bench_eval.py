"""Evaluation benchmark: DeepCAD-protocol agreement and speed of the metrics and view selection.

    python benchmarks/bench_eval.py [--out benchmarks/results/eval.md] [--shapes 4096]

* agreement: ``evaluate_results`` on every fixture result folder against DeepCAD's own
  ``*_acc_stat.txt`` (absolute difference of ACC_cmd / ACC_param); on ``exact`` with the reference
  GT clouds, the per-shape Chamfer distance x10^3 next to the one of DeepCAD's own reconstruction
  (``reference/pc_vec``, mean over 5 GT subsamples);
* speed: accuracy metrics (all four, batches of 64 padded to 60 rows) in shapes/s; Chamfer
  scoring (build + sample + CD, 2 workers) in shapes/s on the 7 fixture shapes after the pool
  is warm; GAD on 36 frames of 518x518 and on a 300-frame 256x256 video without cameras.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "fixtures" / "deepcad"


def acc_agreement() -> list[str]:
    from cadrecon.eval.deepcad import evaluate_results

    rows = ["| folder | ACC_cmd | DeepCAD | abs diff | ACC_param | DeepCAD | abs diff |", "|---|---|---|---|---|---|---|"]
    for variant in ("exact", "shift2", "noisy"):
        report = evaluate_results(FIXTURES / "eval" / variant, progress=False)
        text = (FIXTURES / "eval" / f"{variant}_acc_stat.txt").read_text()
        cmd = float(re.search(r"\(ACC_cmd\): (\S+)", text).group(1))
        param = float(re.search(r"\(ACC_param\): (\S+)", text).group(1))
        rows.append(f"| {variant} | {report['acc_cmd']:.16g} | {cmd:.16g} | {abs(report['acc_cmd'] - cmd):.1e} "
                    f"| {report['acc_param']:.16g} | {param:.16g} | {abs(report['acc_param'] - param):.1e} |")
    return rows


def chamfer_agreement_and_speed() -> list[str]:
    from cadrecon.cad.deepcad_io import iter_results
    from cadrecon.cad.pointcloud import chamfer_distance, read_point_cloud, subsample
    from cadrecon.cad.pool import WorkerPool
    from cadrecon.metrics.reconstruction import score_reconstructions

    ids, vectors = zip(*[(i, out) for i, out, _ in iter_results(FIXTURES / "eval" / "exact")])
    clouds = [read_point_cloud(FIXTURES / "reference" / "pc_gt" / f"{i}.ply") for i in ids]
    with WorkerPool(workers=2) as pool:
        score_reconstructions(ids, vectors, clouds, pool=pool)  # warm the workers
        start = time.perf_counter()
        rounds = 3
        per_seed = [score_reconstructions(ids, vectors, clouds, seed=seed, pool=pool) for seed in range(rounds)]
        elapsed = time.perf_counter() - start
    rows = ["| shape | CD x10^3, cadrecon (seeds 0-2) | CD x10^3, DeepCAD's reconstruction |", "|---|---|---|"]
    for k, shape_id in enumerate(ids):
        ours = ", ".join(f"{scores[k].chamfer * 1e3:.3f}" for scores in per_seed)
        theirs = read_point_cloud(FIXTURES / "reference" / "pc_vec" / f"{shape_id}.ply")
        reference = np.mean([chamfer_distance(subsample(clouds[k], 2000, s), theirs) for s in range(5)]) * 1e3
        rows.append(f"| {shape_id} | {ours} | {reference:.3f} |")
    rows.append("")
    rows.append(f"Chamfer scoring (build + sample + CD), warm pool of 2 workers: {rounds * len(ids) / elapsed:.1f} "
                f"shapes/s wall ({elapsed / (rounds * len(ids)) * 1e3:.0f} ms per shape)")
    return rows


def accuracy_speed(n_shapes: int) -> str:
    from cadrecon.cad.deepcad_io import iter_results
    from cadrecon.metrics.accuracy import (CommandAccuracy, CommandBreakdown, ParameterAccuracy,
                                           PrimitiveAccuracy, pad_programs)

    _, outs, gts = zip(*iter_results(FIXTURES / "eval" / "noisy"))
    preds = pad_programs([outs[i % len(outs)] for i in range(n_shapes)], length=60)
    target = pad_programs([gts[i % len(gts)] for i in range(n_shapes)], length=60)
    metrics = [CommandAccuracy(), ParameterAccuracy(), CommandBreakdown(), PrimitiveAccuracy()]
    start, start_cpu = time.perf_counter(), time.process_time()
    for begin in range(0, n_shapes, 64):
        for metric in metrics:
            metric.update(preds[begin:begin + 64], target[begin:begin + 64])
    for metric in metrics:
        metric.compute()
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return (f"Accuracy metrics (4 metrics, batches of 64 x 60 rows, {n_shapes} shapes): "
            f"{n_shapes / cpu:.0f} shapes per CPU second ({n_shapes / wall:.0f} shapes/s wall)")


def selection_speed() -> list[str]:
    from cadrecon.render.trajectory import HandheldOrbit
    from cadrecon.selection import GeometryAwareSelection, UniformSelection, ViewCandidates

    rng = np.random.default_rng(0)
    trajectory = HandheldOrbit().sample(0, (518, 518), center=(0, 0, 0), radius=0.75)
    images = rng.integers(0, 256, size=(36, 518, 518, 3), dtype=np.uint8)
    posed = ViewCandidates(images, trajectory.intrinsics(), trajectory.extrinsics())
    video = ViewCandidates(rng.integers(0, 256, size=(300, 256, 256, 3), dtype=np.uint8))
    rows = []
    for label, frames in (("GAD, 36 posed frames 518x518, k=8", posed), ("GAD, 300-frame video 256x256 without cameras, k=8", video)):
        start, start_cpu = time.perf_counter(), time.process_time()
        picks = GeometryAwareSelection().select(frames, 8)
        rows.append(f"{label}: {(time.process_time() - start_cpu) * 1e3:.0f} ms CPU "
                    f"({(time.perf_counter() - start) * 1e3:.0f} ms wall) -> {picks}")
    start_cpu = time.process_time()
    UniformSelection().select(video, 8)
    rows.append(f"uniform, 300 frames: {(time.process_time() - start_cpu) * 1e6:.0f} us CPU")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "eval.md"))
    parser.add_argument("--shapes", type=int, default=4096)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    lines = [f"# Evaluation benchmark ({datetime.date.today()})", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads 1, "
             f"load average at start {load:.1f} (the cores are shared; speeds are lower bounds).",
             "Command: `python benchmarks/bench_eval.py`", "", "## DeepCAD ACC agreement", ""]
    lines += acc_agreement()
    lines += ["", "## Chamfer distance on `exact` against DeepCAD's own reconstruction", ""]
    lines += chamfer_agreement_and_speed()
    lines += ["", "## Speed", "", accuracy_speed(args.shapes), ""]
    lines += [f"- {row}" for row in selection_speed()]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
