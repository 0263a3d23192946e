"""``cadrecon reconstruct`` on the hand-held video fixture (benchmarks/make_handheld_video.py): a
synthetic part in the ``photo`` style along a hand-held orbit, as an mp4 and its frames, with noisy
SfM cameras; reconstructed with and without the cameras, each result's Chamfer distance and IoU
to the truth.

    python benchmarks/bench_reconstruct_video.py --ckpt CKPT [--fixture DIR | fixture options]
        [--out benchmarks/results/reconstruct_video.md --picture benchmarks/results/reconstruct_video.png]

Runs, each the command line in its own process:

* ``--images frames/ --cameras sparse/``: the README's COLMAP route (the video's frames as ffmpeg
  extracts them, a COLMAP text model);
* ``--video video.mp4 --cameras cameras.json``: the same noisy cameras named by frame index;
* ``--video video.mp4``: no cameras (the model's no-camera token).

**Alignment.** The truth is the program the frames were rendered from, in its own (DeepCAD) frame;
a reconstruction is in the model's frame, which with cameras is the cameras' frame moved to their
look-at point and scaled to the training distance, and without cameras whatever the model assumes.
Both are scored by cadrille's protocol (:class:`cadrecon.metrics.cadrille.CadrilleJob`): each
solid's fine mesh is centred on its bounding box and scaled by its largest extent into the unit
cube, then the Chamfer distance (8192 surface points each way, squared distances, summed; shown
x10^3 as cadrille's tables do) and the volumetric IoU are taken. That removes translation and
scale, not rotation: a reconstruction turned against the truth scores as wrong.

**Size.** A run with cameras also writes ``model_camera_frame.step``, the solid in the camera
file's frame and units. The truth in that frame is the program's solid taken into the fixture's
SfM gauge (``world = scale * x + shift``, ``fixture.json``); the record compares the two
axis-aligned bounding boxes: each extent's ratio to the truth's (the part's size, checked within
5%) and the centres' distance as a share of the truth's diagonal (where it is).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import cpu_model, load_script

ROOT = Path(__file__).resolve().parents[1]


def variants(fixture: Path) -> dict[str, list[str]]:
    return {"frames + COLMAP sparse/": ["--images", str(fixture / "frames"), "--cameras", str(fixture / "sparse")],
            "video + cameras.json": ["--video", str(fixture / "video.mp4"), "--cameras", str(fixture / "cameras.json")],
            "video, no cameras": ["--video", str(fixture / "video.mp4")]}


def run_reconstruct(ckpt: str, arguments: list[str], out: Path) -> dict:
    command = [sys.executable, "-m", "cadrecon.cli", "reconstruct", "--ckpt", ckpt, *arguments, "-o", str(out)]
    start = time.perf_counter()
    done = subprocess.run(command, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(command)} exited {done.returncode}:\n{done.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {"exit": done.returncode, "wall_s": wall, "summary": summary, "step": (out / "model.step").is_file(),
            "program": np.load(out / "program.npy")}


def score(program: np.ndarray, truth: np.ndarray, name: str) -> dict:
    from cadrecon.metrics.cadrille import CadrilleJob

    result = CadrilleJob(seed=0)((name, program, truth))
    return {"cd": result.chamfer, "iou": result.iou, "reason": result.reason or result.iou_reason}


def bounding_box(shape) -> tuple[np.ndarray, np.ndarray]:
    """An OCC shape's tight axis-aligned bounding box: (min xyz, max xyz)."""
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    low, high = box.CornerMin(), box.CornerMax()
    return np.array([low.X(), low.Y(), low.Z()]), np.array([high.X(), high.Y(), high.Z()])


def camera_frame_size(step: Path, truth: np.ndarray, gauge: dict) -> dict:
    """``step`` (model_camera_frame.step) against the truth's solid in the cameras' gauge (module
    docstring, "Size"): per-axis extent ratios, and the centre offset over the truth's diagonal."""
    from cadrecon.cad.kernel import build_solid
    from cadrecon.cad.mesh import read_step
    from cadrecon.cad.sequence import CADSequence

    low, high = bounding_box(build_solid(CADSequence.from_vector(truth).to_geometry()).shape)
    scale, shift = float(gauge["scale"]), np.asarray(gauge["shift"], dtype=float)
    true_low, true_high = scale * low + shift, scale * high + shift
    got_low, got_high = bounding_box(read_step(step))
    ratios = (got_high - got_low) / (true_high - true_low)
    offset = np.linalg.norm((got_low + got_high) / 2 - (true_low + true_high) / 2)
    return {"true_extents": (true_high - true_low).tolist(), "extents": (got_high - got_low).tolist(),
            "extent_ratios": ratios.tolist(), "worst_extent_error": float(np.max(np.abs(ratios - 1))),
            "centre_offset_share": float(offset / np.linalg.norm(true_high - true_low))}


def picture(fixture: Path, preview: Path, out: Path, frames: int = 4, height: int = 160) -> list[int]:
    """A few of the video's frames in a row, the reconstruction's preview.png below, one PNG; the
    frame numbers (from 0) shown."""
    from PIL import Image

    names = sorted((fixture / "frames").glob("*.png"))
    picks = [int(i) for i in np.linspace(0, len(names) - 1, frames, endpoint=False)]
    tiles = []
    for index in picks:
        image = Image.open(names[index]).convert("RGB")
        tiles.append(image.resize((round(image.width * height / image.height), height), Image.LANCZOS))
    width = sum(t.width for t in tiles)
    result = Image.open(preview).convert("RGB")
    result = result.resize((width, round(result.height * width / result.width)), Image.LANCZOS)
    strip = Image.new("RGB", (width, height + 6 + result.height), "white")
    x = 0
    for tile in tiles:
        strip.paste(tile, (x, 0))
        x += tile.width
    strip.paste(result, (0, height + 6))
    strip.quantize(colors=192, method=Image.Quantize.MEDIANCUT).save(out, optimize=True)  # a small PNG
    return picks


def markdown(record: dict, command: str) -> str:
    s = record["setup"]
    fx = record["fixture"]
    lines = [
        f"# `cadrecon reconstruct` on a hand-held `{s['style']}` video", "",
        f"- date: {s['date']}; machine: {s['machine']}, load average before {s['load_before']:.1f}, after "
        f"{s['load_after']:.1f} (shared)",
        f"- command: `{command}`",
        f"- checkpoint: `{s['ckpt']}`",
        f"- fixture: `python benchmarks/make_handheld_video.py -o {s['fixture']} --style {s['style']} "
        f"--seed {fx['program']['seed']} --index {fx['program']['index']}` ({fx['program']['id']}, "
        f"{fx['video']['frames']} frames of {fx['video']['width']}x{fx['video']['height']} at {fx['video']['fps']:g} "
        f"fps, style {s['style']}; pose noise {fx['pose_noise']['rotation_noise_deg']} deg rotation, "
        f"{100 * fx['pose_noise']['translation_noise']:g}% of the distance translation, in an SfM gauge of scale "
        f"{fx['pose_noise']['gauge']['scale']})",
        "- alignment: both solids in cadrille's unit cube (bounding-box centre, largest extent 1); CD: 8192 points "
        "each way, x10^3; IoU volumetric (module docstring of benchmarks/bench_reconstruct_video.py)",
        "- size: `model_camera_frame.step`'s bounding box against the truth's in the camera file's frame and units "
        "(x, y, z extent ratios; the centres' distance as a share of the truth's diagonal)", "",
        "| input | command | exit | solid | CD x10^3 | IoU | size: extent ratios (centre off) | cameras used "
        "| usable frames | views (frames) | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, run in record["runs"].items():
        summary = run["summary"]
        cd = "n/a" if run["cd"] is None else f"{1000 * run['cd']:.2f}"
        iou = "n/a" if run["iou"] is None else f"{run['iou']:.3f}"
        frames = ", ".join(Path(str(v["frame"])).name for v in summary["views"])  # a frame number or an image
        size = run.get("size")
        size = "n/a" if not size else (", ".join(f"{r:.3f}" for r in size["extent_ratios"])
                                       + f" ({100 * size['centre_offset_share']:.1f}%)")
        lines.append(f"| {name} | `cadrecon reconstruct --ckpt CKPT {run['arguments']} -o OUT` | {run['exit']} "
                     f"| {summary['solid']['status']} | {cd} | {iou} | {size} | {summary['cameras'].get('used_by_model')} "
                     f"| {summary['input']['usable']} of {summary['input']['candidates']} | {frames} | {run['wall_s']:.0f} |")
    lines += ["", "What the runs said (summary.json `warnings`, each kind once, with the number of frames):", ""]
    for name, run in record["runs"].items():
        kinds: dict[str, int] = {}
        for warning in run["summary"].get("warnings", []):
            kind = re.sub(r"\d+", "N", warning.split(": ", 1)[-1])  # after the frame's name, numbers as N
            kinds[kind] = kinds.get(kind, 0) + 1
        said = "; ".join(f"{count} x {kind}" if count > 1 else kind for kind, count in kinds.items()) or "nothing"
        lines.append(f"- {name}: {said}")
    if record.get("picture"):
        lines += ["", f"Frames {', '.join(record['picture_frames'])} of the video, and the reconstruction from "
                  f"`{record['picture_run']}` (its preview.png):", "",
                  f"![frames and reconstruction]({Path(record['picture']).name})"]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--fixture", help="an existing fixture folder (else one is made under --work)")
    parser.add_argument("--work", default="runs/reconstruct_video", help="where fixture and outputs go")
    parser.add_argument("--out", help="write the markdown record here")
    parser.add_argument("--picture", help="write the frames-and-reconstruction PNG here")
    parser.add_argument("--style", default="photo", help="the fixture's render style when one is made (default: photo)")
    parser.add_argument("--seed", type=int, default=11,
                        help="the synthetic stream of the fixture's part when one is made (default: 11, a stream no "
                             "quickstart model trains on; 0 is the quickstart benchmark's, whose training programs "
                             "the quickstart model's memory holds)")
    parser.add_argument("--index", type=int, default=3, help="the part's index in that stream (default: 3)")
    options = parser.parse_args()

    load_before = os.getloadavg()[0]
    work = Path(options.work)
    fixture = Path(options.fixture) if options.fixture else work / "fixture"
    if not options.fixture:
        load_script("make_handheld_video").make_fixture(fixture, style=options.style, seed=options.seed,
                                                         index=options.index)
    truth = np.load(fixture / "truth.npy")
    made = json.loads((fixture / "fixture.json").read_text())
    runs = {}
    for index, (name, arguments) in enumerate(variants(fixture).items()):
        run = run_reconstruct(options.ckpt, arguments, work / f"out{index}")
        run.update(score(run.pop("program"), truth, f"run{index}"))
        step = work / f"out{index}" / "model_camera_frame.step"
        run["size"] = camera_frame_size(step, truth, made["pose_noise"]["gauge"]) if step.is_file() else None
        run["arguments"] = " ".join(arguments).replace(str(fixture), "FIXTURE")
        runs[name] = run
    record = {"setup": {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                        "machine": f"{cpu_model()}, {os.cpu_count()} cores", "load_before": load_before,
                        "load_after": os.getloadavg()[0], "ckpt": options.ckpt, "fixture": str(fixture),
                        "style": made["style"]["name"]},
              "fixture": made, "runs": runs}
    if options.picture:
        picks = picture(fixture, work / "out0" / "preview.png", Path(options.picture))
        record.update(picture=options.picture, picture_run=next(iter(runs)), picture_frames=[str(i) for i in picks])
    print(json.dumps({name: {k: v for k, v in run.items() if k != "summary"} for name, run in runs.items()},
                     indent=1, default=str))
    if options.out:
        Path(options.out).write_text(markdown(record, "python benchmarks/bench_reconstruct_video.py "
                                              + " ".join(sys.argv[1:])))


if __name__ == "__main__":
    main()
