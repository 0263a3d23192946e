"""Evaluation benchmark: agreement of both protocols with their reference code, and speed of the
metrics and view selection.

    python benchmarks/bench_eval.py [--out benchmarks/results/eval.md] [--shapes 4096]
                                    [--cadrille-evaluate PATH/evaluate.py]

* agreement: ``evaluate_results`` on every fixture result folder against DeepCAD's own
  ``*_acc_stat.txt`` (absolute difference of ACC_cmd / ACC_param); on ``exact`` with the reference
  GT clouds, the per-shape Chamfer distance x10^3 next to the one of DeepCAD's own reconstruction
  (``reference/pc_vec``, mean over 5 GT subsamples); on DeepCAD's 400 fuzz files, the invalid
  decisions of DeepCAD's ``evaluate_ae_cd.py`` (``decisions.json``) next to ours, with DeepCAD's
  decoding and with the strict decoder;
* cadrille agreement (with ``--cadrille-evaluate``, the ``evaluate.py`` of col14m/cadrille, whose
  functions are imported, not copied): on the fixture predictions against GT meshes made from
  their GT programs, our ``volumetric_iou`` / ``chamfer_8192`` next to cadrille's ``compute_iou`` /
  ``compute_chamfer_distance`` on the same meshes, and cadrille's IoU on the mesh its own
  pipeline makes (cadquery ``tessellate(0.001, 0.1)``, STL round trip, its normalisation);
* speed: accuracy metrics (all four, batches of 64 padded to 60 rows) in shapes/s; the geometric
  protocols (build + sample + distances, warm pool of 2 workers) in shapes/s on the fixture
  results and the fuzz files: the code before DeepCAD's decoding (strict ``BuildJob``) beside the
  deepcad protocol, its ``--strict`` variant and the cadrille protocol, in the same run; GAD on
  36 frames of 518x518 and on a 300-frame 256x256 video without cameras.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import tempfile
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


def _results(folder: Path):
    from cadrecon.cad.deepcad_io import iter_results

    ids, outs, gts = zip(*iter_results(folder))
    return list(ids), list(outs), list(gts)


def _gt_clouds(ids):
    from cadrecon.cad.pointcloud import read_point_cloud

    clouds = {i: read_point_cloud(FIXTURES / "reference" / "pc_gt" / f"{i}.ply") for i in {x[:8] for x in ids}}
    return [clouds[i[:8]] for i in ids]


def fuzz_agreement() -> list[str]:
    import json

    from cadrecon.metrics.reconstruction import CONVERT_FAILED, CREATE_FAILED, score_reconstructions

    folder = FIXTURES / "fuzz"
    expected = json.loads((folder / "decisions.json").read_text())
    ids, outs, _ = _results(folder)
    clouds = _gt_clouds(ids)
    rows = ["| decisions of | ok | create_CAD failed | convert pc failed | other | files that differ from DeepCAD's |",
            "|---|---|---|---|---|---|"]
    counts = {o: sum(v == o for v in expected.values()) for o in ("ok", CREATE_FAILED, CONVERT_FAILED)}
    rows.append(f"| DeepCAD's evaluate_ae_cd.py (decisions.json) | {counts['ok']} | {counts[CREATE_FAILED]} "
                f"| {counts[CONVERT_FAILED]} | 0 | - |")
    for label, strict in (("cadrecon, DeepCAD's decoding (default)", False), ("cadrecon, --strict", True)):
        scores = score_reconstructions(ids, outs, clouds, strict=strict)
        decided = {s.id: "ok" if not s.invalid else next((o for o in (CREATE_FAILED, CONVERT_FAILED)
                                                          if s.reason.startswith(o)), "other") for s in scores}
        got = {o: sum(v == o for v in decided.values()) for o in ("ok", CREATE_FAILED, CONVERT_FAILED, "other")}
        rows.append(f"| {label} | {got['ok']} | {got[CREATE_FAILED]} | {got[CONVERT_FAILED]} | {got['other']} "
                    f"| {sum(decided[k] != v for k, v in expected.items())} |")
    return rows


def _old_scoring(ids, outs, clouds, pool, seed: int = 0) -> int:
    """Chamfer scoring as it was before DeepCAD's decoding: the strict decoder through BuildJob."""
    from cadrecon.cad.mesh import BuildJob
    from cadrecon.cad.pointcloud import chamfer_distance, normalize_prediction, subsample
    from cadrecon.cad.sequence import vector_geometry
    from cadrecon.metrics.reconstruction import gt_subsample_seed

    job = BuildJob(n_points=2000, seed=seed, require_valid=False, convert=vector_geometry)
    valid = 0
    for result in pool.imap_unordered(job, list(zip(ids, outs))):
        if result.ok:
            k = result.index
            chamfer_distance(subsample(clouds[k], 2000, gt_subsample_seed(seed, ids[k])),
                             normalize_prediction(result.value.points))
            valid += 1
    return valid


def protocol_speed(rounds: int = 3) -> list[str]:
    """Each path over the same shapes, interleaved for ``rounds`` rounds (the machine is shared:
    the best round of each path is the least disturbed one)."""
    from cadrecon.cad.pool import WorkerPool
    from cadrecon.eval.cadrille import gt_mesh_path, write_gt_meshes
    from cadrecon.metrics.cadrille import score_cadrille
    from cadrecon.metrics.reconstruction import score_reconstructions

    rows = [f"| shapes | path | shapes/s wall (best of {rounds}) | ms per shape | invalid |", "|---|---|---|---|---|"]
    for label, folder in (("21 fixture results (exact, shift2, noisy)", None), ("400 fuzz files", FIXTURES / "fuzz")):
        if folder is None:
            parts = [_results(FIXTURES / "eval" / v) for v in ("exact", "shift2", "noisy")]
            ids, outs = [i for p in parts for i in p[0]], [o for p in parts for o in p[1]]
        else:
            ids, outs, _ = _results(folder)
        clouds = _gt_clouds(ids)
        with tempfile.TemporaryDirectory() as tmp:
            write_gt_meshes(FIXTURES / "eval" / "exact", tmp)
            meshes = [str(gt_mesh_path(tmp, i[:8])) for i in ids]
            with WorkerPool(workers=2) as pool:
                score_reconstructions(ids[:4], outs[:4], clouds[:4], pool=pool)  # warm the workers
                paths = {
                    "before (strict decoder, BuildJob)": lambda: len(ids) - _old_scoring(ids, outs, clouds, pool),
                    "deepcad protocol": lambda: sum(s.invalid for s in score_reconstructions(ids, outs, clouds,
                                                                                             pool=pool)),
                    "deepcad protocol --strict": lambda: sum(s.invalid for s in score_reconstructions(
                        ids, outs, clouds, pool=pool, strict=True)),
                    "cadrille protocol (8192 points, IoU)": lambda: sum(s.invalid for s in score_cadrille(
                        ids, outs, meshes, pool=pool)),
                }
                best = {name: float("inf") for name in paths}
                invalid = {}
                for _ in range(rounds):
                    for name, run in paths.items():
                        start = time.perf_counter()
                        invalid[name] = run()
                        best[name] = min(best[name], time.perf_counter() - start)
        for name, elapsed in best.items():
            rows.append(f"| {label} | {name} | {len(ids) / elapsed:.1f} | {elapsed / len(ids) * 1e3:.0f} "
                        f"| {invalid[name]} |")
    return rows


def decoding_cost_serial() -> str:
    """Where the deepcad protocol's extra time goes, in one process over the fuzz files: the shapes
    both decoders build, and the ones only DeepCAD's decoding builds."""
    from cadrecon.metrics.reconstruction import DeepcadJob

    ids, outs, _ = _results(FIXTURES / "fuzz")
    lenient, strict = DeepcadJob(), DeepcadJob(strict=True)
    lenient(("warm-up", outs[0]))
    strict(("warm-up", outs[0]))
    both, only_lenient = [0, 0.0, 0.0], [0, 0.0]
    for shape_id, vec in zip(ids, outs):
        start = time.perf_counter()
        lenient_failed = lenient((shape_id, vec))[0]
        lenient_s = time.perf_counter() - start
        start = time.perf_counter()
        strict_failed = strict((shape_id, vec))[0]
        strict_s = time.perf_counter() - start
        if lenient_failed is None and strict_failed is None:
            both = [both[0] + 1, both[1] + lenient_s, both[2] + strict_s]
        elif lenient_failed is None:
            only_lenient = [only_lenient[0] + 1, only_lenient[1] + lenient_s]
    return (f"One process, fuzz files: the {both[0]} shapes both decoders build take {both[1]:.2f} s with DeepCAD's "
            f"decoding and {both[2]:.2f} s with the strict one; the {only_lenient[0]} shapes only DeepCAD's decoding "
            f"builds (and DeepCAD samples) add {only_lenient[1]:.2f} s.")


def deepcad_cd_agreement(stats: Path) -> list[str]:
    """``evaluate_results`` on each fixture folder beside DeepCAD's own ``evaluate_ae_cd.py``
    output for it (``stats/<variant>_pc_stat.txt``): invalid shapes and CD statistics."""
    from cadrecon.eval.deepcad import evaluate_results

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "0000"
        root.mkdir()
        for ply in (FIXTURES / "reference" / "pc_gt").glob("*.ply"):
            (root / ply.name).symlink_to(ply)
        rows = ["| folder | invalid (DeepCAD / ours / --strict) | same invalid ids | mean CD x10^3 DeepCAD / ours "
                "| median CD x10^3 DeepCAD / ours |", "|---|---|---|---|---|"]
        for variant in ("exact", "shift2", "noisy"):
            text = (stats / f"{variant}_pc_stat.txt").read_text()
            theirs_invalid = set(re.findall(r"^\d+\t(\d{8})\S*\tNone$", text, flags=re.M))
            mean = float(re.search(r"avg dist: (\S+)", text).group(1))
            med = float(re.search(r"med dist: (\S+)", text).group(1))
            ours = evaluate_results(FIXTURES / "eval" / variant, Path(tmp), progress=False)
            strict = evaluate_results(FIXTURES / "eval" / variant, Path(tmp), progress=False, strict=True)
            rows.append(f"| {variant} | {len(theirs_invalid)} / {ours['n_invalid']} / {strict['n_invalid']} "
                        f"| {'yes' if set(ours['invalid_shapes']) == theirs_invalid else 'NO'} "
                        f"| {mean * 1e3:.3f} / {ours['cd_mean'] * 1e3:.3f} | {med * 1e3:.3f} / {ours['cd_median'] * 1e3:.3f} |")
    rows += ["", "DeepCAD's script draws its GT subsample and its prediction points unseeded; ours are seeded "
                 "(seed 0), so the CD statistics agree up to that sampling noise (per shape about 1-3%, "
                 "the `exact` table above)."]
    return rows


def cadrille_agreement(evaluate_py: Path) -> list[str]:
    """Our IoU / CD against cadrille's own functions on the same meshes (see the module docstring)."""
    import importlib.util

    import cadquery as cq
    import trimesh

    from cadrecon.cad.deepcad_decoding import build_prediction
    from cadrecon.cad.errors import CadError
    from cadrecon.metrics.cadrille import chamfer_8192, program_volume_mesh, volumetric_iou

    spec = importlib.util.spec_from_file_location("cadrille_evaluate", evaluate_py)
    cadrille = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cadrille)

    def cadrille_pipeline_mesh(vec, tmp: Path):
        """What cadrille's run_cd_single makes of the same solid: its tessellation, STL, normalisation."""
        mesh = cadrille.compound_to_mesh(cq.Shape.cast(build_prediction(vec).shape))
        mesh.export(str(tmp / "pred.stl"))
        mesh = trimesh.load_mesh(str(tmp / "pred.stl"))
        mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2.0)
        extent = np.max(mesh.extents)
        if extent > 1e-7:
            mesh.apply_scale(1.0 / extent)
        mesh.apply_translation([0.5, 0.5, 0.5])
        return mesh

    rows = ["| result | IoU ours | IoU cadrille, same meshes | IoU cadrille, its mesh pipeline "
            "| CD x10^3 ours (seeds 0-4: mean ± std) | CD x10^3 cadrille (5 draws: mean ± std) |",
            "|---|---|---|---|---|---|"]
    iou_diffs, pipeline_diffs, cd_gaps, cd_noise = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("exact", "shift2", "noisy"):
            ids, outs, gts = _results(FIXTURES / "eval" / variant)
            for shape_id, out, gt in zip(ids, outs, gts):
                gt_mesh = program_volume_mesh(gt, strict=True)
                try:
                    pred_mesh = program_volume_mesh(out)
                except CadError:
                    rows.append(f"| {variant}/{shape_id} | invalid | | | | |")
                    continue
                ours, _ = volumetric_iou(gt_mesh, pred_mesh)
                theirs = cadrille.compute_iou(gt_mesh, pred_mesh)
                pipeline = cadrille.compute_iou(gt_mesh, cadrille_pipeline_mesh(out, Path(tmp)))
                if ours is not None and theirs is not None:
                    iou_diffs.append(abs(ours - theirs))
                if ours is not None and pipeline is not None:
                    pipeline_diffs.append(abs(ours - pipeline))
                cd_ours = [chamfer_8192(gt_mesh, pred_mesh, 8192, seed) * 1e3 for seed in range(5)]
                cd_theirs = []
                for seed in range(5):
                    np.random.seed(seed)  # cadrille samples with numpy's global generator
                    cd_theirs.append(cadrille.compute_chamfer_distance(gt_mesh, pred_mesh, 8192) * 1e3)
                noise = max(np.std(cd_ours), np.std(cd_theirs))
                cd_gaps.append(abs(np.mean(cd_ours) - np.mean(cd_theirs)) / (noise * np.sqrt(2 / 5)))
                cd_noise.append(np.std(cd_ours) / np.mean(cd_ours))

                def show(value):
                    return "None" if value is None else f"{value:.6f}"

                rows.append(f"| {variant}/{shape_id} | {show(ours)} | {show(theirs)} | {show(pipeline)} "
                            f"| {np.mean(cd_ours):.4f} ± {np.std(cd_ours):.4f} "
                            f"| {np.mean(cd_theirs):.4f} ± {np.std(cd_theirs):.4f} |")
    rows += ["", f"Largest |IoU ours - IoU cadrille| on the same meshes: {max(iou_diffs):.2e} "
                 f"({len(iou_diffs)} shapes); against cadrille's own mesh pipeline: {max(pipeline_diffs):.2e}. "
                 f"Chamfer: the gap between the two 5-draw means is at most {max(cd_gaps):.1f} times the "
                 f"standard error of that gap (std of one draw x sqrt(2/5)); the sampling noise of one draw "
                 f"is {np.median(cd_noise):.1%} of the distance in the median shape, {max(cd_noise):.1%} at most."]
    return rows


def accuracy_speed(n_shapes: int) -> str:
    from cadrecon.cad.deepcad_io import iter_results
    from cadrecon.metrics.accuracy import (
        CommandAccuracy,
        CommandBreakdown,
        ParameterAccuracy,
        PrimitiveAccuracy,
        pad_programs,
    )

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
    parser.add_argument("--cadrille-evaluate", type=Path, default=None,
                        help="col14m/cadrille's evaluate.py, for the cadrille agreement section")
    parser.add_argument("--deepcad-stats", type=Path, default=None,
                        help="folder of <variant>_pc_stat.txt that DeepCAD's evaluate_ae_cd.py wrote for the "
                             "fixture folders exact, shift2, noisy")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    lines = [f"# Evaluation benchmark ({datetime.date.today()})", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads 1, "
             f"load average at start {load:.1f} (the cores are shared; speeds are lower bounds).",
             f"Command: `python benchmarks/bench_eval.py"
             f"{' --cadrille-evaluate ' + str(args.cadrille_evaluate) if args.cadrille_evaluate else ''}"
             f"{' --deepcad-stats ' + str(args.deepcad_stats) if args.deepcad_stats else ''}`",
             ""]
    if args.cadrille_evaluate is not None or args.deepcad_stats is not None:
        lines += ["Reference code: `--cadrille-evaluate` is `evaluate.py` of col14m/cadrille (commit 68e79b7) as "
                  "fetched; `--deepcad-stats` holds the `<variant>_pc_stat.txt` that DeepCAD's own "
                  "`evaluation/evaluate_ae_cd.py` (ChrisWu1997/DeepCAD f7b3507, run through "
                  "`../shared/tools/deepcad-reference/setup.sh`) wrote for copies of "
                  "`../shared/fixtures/deepcad/eval/{exact,shift2,noisy}`, with `data/pc_cad/0000` linking "
                  "`reference/pc_gt`: `python evaluate_ae_cd.py --src COPY/VARIANT` in its `evaluation/`.", ""]
    lines += ["## DeepCAD ACC agreement", ""]
    lines += acc_agreement()
    lines += ["", "## Chamfer distance on `exact` against DeepCAD's own reconstruction", ""]
    lines += chamfer_agreement_and_speed()
    if args.deepcad_stats is not None:
        lines += ["", "## Invalid shapes and CD against DeepCAD's evaluate_ae_cd.py on the fixture folders", ""]
        lines += deepcad_cd_agreement(args.deepcad_stats)
    lines += ["", "## Invalid decisions on DeepCAD's 400 fuzz files", ""]
    lines += fuzz_agreement()
    if args.cadrille_evaluate is not None:
        lines += ["", "## cadrille protocol against cadrille's evaluate.py", ""]
        lines += cadrille_agreement(args.cadrille_evaluate)
    lines += ["", "## Speed of the geometric protocols (same run, warm pool of 2 workers)", ""]
    lines += protocol_speed()
    lines += ["", decoding_cost_serial()]
    lines += ["", "## Speed", "", accuracy_speed(args.shapes), ""]
    lines += [f"- {row}" for row in selection_speed()]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
