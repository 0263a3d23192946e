"""Renderer throughput: views/s of each renderer on a CAD part, one process, after warm-up.

    python benchmarks/bench_render.py [--sizes 224 512 518] [--repeats 3] [--output benchmarks/results/render.md]

The part is a filleted plate with four holes and a bored boss, tessellated by cadquery as the
shard builder does (about 1.8k faces); the cameras are one 36-view hand-held orbit. Each
measurement renders all 36 views (RGB, depth and mask read back to numpy) and the best of
``--repeats`` runs is reported, with the CPU time the process (all its threads, llvmpipe's
included) spent on that run: on a shared, overloaded machine wall-clock rates mostly measure the
other jobs, while views per CPU-second stays close to what an idle core delivers.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
from pathlib import Path

import numpy as np
import trimesh

from cadrecon.render import HandheldOrbit, build_renderer


def cad_part() -> trimesh.Trimesh:
    import cadquery as cq

    part = (
        cq.Workplane("XY")
        .box(1.2, 0.8, 0.15)
        .faces(">Z").workplane().rarray(0.8, 0.4, 2, 2).hole(0.12)
        .faces(">Z").workplane().circle(0.22).extrude(0.35)
        .faces(">Z").workplane().hole(0.2)
        .edges("|Z").fillet(0.05)
    )
    vertices, faces = part.val().tessellate(0.002, 0.2)
    return trimesh.Trimesh(np.array([vertex.toTuple() for vertex in vertices]), np.array(faces))


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def views_per_second(name: str, mesh: trimesh.Trimesh, size: int, repeats: int) -> tuple[float, float, str]:
    """Best wall-clock views/s, views per CPU-second of the same run, and the renderer that ran."""
    trajectory = HandheldOrbit(num_views=36).sample(0, (size, size), points=mesh.vertices)
    intrinsics, extrinsics = trajectory.intrinsics(), trajectory.extrinsics()
    renderer = build_renderer(name)
    used = renderer.render(mesh, intrinsics[:1], extrinsics[:1], (size, size)).renderer  # warm-up
    best_wall, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        renderer.render(mesh, intrinsics, extrinsics, (size, size))
        wall, cpu = time.perf_counter() - start_wall, time.process_time() - start_cpu
        if wall < best_wall:
            best_wall, best_cpu = wall, cpu
    return len(extrinsics) / best_wall, len(extrinsics) / best_cpu, used


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[224, 512, 518])
    parser.add_argument("--renderers", nargs="+", default=["egl", "raycast"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", type=Path, default=None, help="write a markdown report here")
    args = parser.parse_args()

    mesh = cad_part()
    load_before = os.getloadavg()[0]
    rows = []
    for name in args.renderers:
        for size in args.sizes:
            rate, rate_cpu, used = views_per_second(name, mesh, size, args.repeats)
            rows.append(f"| {name} | {used} | {size}x{size} | {rate:.0f} | {rate_cpu:.0f} |")
            print(rows[-1], flush=True)

    import moderngl

    report = "\n".join(
        [
            "# Renderer throughput",
            "",
            f"- date: {datetime.date.today().isoformat()}",
            f"- machine: {cpu_model()}, {os.cpu_count()} cores, load average before the run "
            f"{load_before:.1f}, after {os.getloadavg()[0]:.1f} (shared machine)",
            f"- software: Python {platform.python_version()}, moderngl {moderngl.__version__}, trimesh {trimesh.__version__}",
            f"- mesh: CAD part from cadquery, {len(mesh.faces)} faces; 36-view hand-held orbit; "
            f"best of {args.repeats} runs of all 36 views after one warm-up view; RGB + depth + mask to numpy",
            f"- command: `python benchmarks/bench_render.py --sizes {' '.join(map(str, args.sizes))} "
            f"--repeats {args.repeats}`",
            "",
            "Wall-clock rates on a shared machine mostly measure the other jobs; views per CPU-second is the",
            "load-robust figure (llvmpipe rasterises on every core, so an idle machine's wall rate is at least",
            "that and up to cores times that).",
            "",
            "| renderer | ran as | size | views/s (wall) | views per CPU-second (all threads) |",
            "|---|---|---|---|---|",
            *rows,
            "",
        ]
    )
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(report)
    print(report)


if __name__ == "__main__":
    main()
