"""Programs per second of the B-Rep kernel: build + validate + sample 2000 points (protocol mesh).

Three measurements, each on the DeepCAD fixtures (7 reference vectors, the 21 convertible
cad_json files built unquantized) and on synthetic programs (``cadrecon.cad.synth``, seed 0):

1. ``phases``: one process, per program: vector/json -> geometry, ``build_solid`` (OCCT build +
   BRepCheck of every profile face and of the result), protocol tessellation -> trimesh, seeded
   2000-point sample. Beside it, DeepCAD's ``CADsolid2pc`` path on the same solid: OCCT meshing,
   an ASCII STL written to a temporary file and read back with ``trimesh.load``, then sampling
   (what pythonocc's ``write_stl_file`` + DeepCAD do), and BRepCheck of the result alone, which
   DeepCAD does not run; so "DeepCAD-equivalent" = build - final check + STL round trip + sample.
2. ``pool``: ``WorkerPool`` with 2 workers over the first ``--pool-programs`` synthetic programs,
   ``BuildJob(n_points=2000)``
   reading each vector file in the worker (as ``cadrecon cad build`` does), for each start method,
   each in a fresh interpreter so that start-up (fork server, imports) is paid as a user pays it;
   plus the cost of replacing a crashed worker.
3. ``cli``: wall clock of one ``cadrecon cad build DIR -o OUT --points 2000`` call over the
   synthetic programs, without and with STEP export (interpreter start and imports included).

The machine is shared with other jobs, so wall-clock rates depend on its load. Where all the work
happens in processes this one waits for (fork workers, the CLI and its workers), their CPU seconds
are counted too, and "CPU-bound rate" = programs / (CPU seconds / 2) is what two otherwise idle
cores would give.

    python benchmarks/bench_kernel.py [--synthetic 300] [--out benchmarks/results/kernel.md]
"""

from __future__ import annotations

import argparse
import datetime
import json
import operator
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FIXTURES = ROOT.parent / "shared" / "fixtures" / "deepcad"
N_POINTS = 2000
START_METHODS = ("fork", "forkserver", "spawn")  # fork is WorkerPool's default in a process like the CLI


def fixture_sources() -> list[Path]:
    from cadrecon.cad.cli import read_program
    from cadrecon.cad.errors import CadError

    sources = sorted((FIXTURES / "reference" / "vec").glob("*.npy"))
    for path in sorted((FIXTURES / "cad_json").rglob("*.json")):
        try:
            read_program(str(path))
        except CadError:  # the three models DeepCAD rejects too
            continue
        sources.append(path)
    return sources


def write_synthetic(n: int, folder: Path) -> float:
    """Synthetic programs (seed 0) as .npy files; returns the generation's wall seconds."""
    from cadrecon.cad.synth import generate_programs

    start = time.perf_counter()
    for data_id, vec in generate_programs(n, seed=0, workers=2):
        np.save(folder / f"{data_id.replace('/', '_')}.npy", vec)
    return time.perf_counter() - start


def deepcad_points(shape, n: int, folder: str) -> np.ndarray:
    """DeepCAD's CADsolid2pc: mesh (0.9, 0.5 rad), ASCII STL file, trimesh.load, sample."""
    import trimesh
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.StlAPI import StlAPI_Writer

    from cadrecon.cad.mesh import check_not_void

    check_not_void(shape)
    BRepTools.Clean_s(shape)
    BRepMesh_IncrementalMesh(shape, 0.9, False, 0.5, True)
    path = os.path.join(folder, "tmp_out.stl")
    writer = StlAPI_Writer()
    writer.ASCIIMode = True
    writer.Write(shape, path)
    points, _ = trimesh.sample.sample_surface(trimesh.load(path), n)
    return points


def phases(sources: list[Path]) -> dict[str, float]:
    """Median ms per program of each phase, in this process (CPU time)."""
    from cadrecon.cad.cli import read_program
    from cadrecon.cad.kernel import build_solid, is_valid
    from cadrecon.cad.mesh import sample_surface, tessellate

    times: dict[str, list[float]] = {k: [] for k in ("geometry", "build", "final_check", "tessellate", "sample",
                                                     "deepcad_stl_and_sample")}
    with tempfile.TemporaryDirectory() as scratch:
        for path in sources:
            clock = time.process_time()
            program = read_program(str(path))
            times["geometry"].append(time.process_time() - clock)
            clock = time.process_time()
            built = build_solid(program)
            times["build"].append(time.process_time() - clock)
            clock = time.process_time()
            is_valid(built.shape)
            times["final_check"].append(time.process_time() - clock)
            clock = time.process_time()
            mesh = tessellate(built.shape)
            times["tessellate"].append(time.process_time() - clock)
            clock = time.process_time()
            sample_surface(mesh, N_POINTS, seed=0)
            times["sample"].append(time.process_time() - clock)
            clock = time.process_time()
            deepcad_points(built.shape, N_POINTS, scratch)
            times["deepcad_stl_and_sample"].append(time.process_time() - clock)
    return {k: 1e3 * statistics.mean(v) for k, v in times.items()}


def cpu_seconds() -> float:
    """CPU seconds of this process and of every child it has waited for."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


def pool_run(folder: str, start_method: str, n: int) -> dict[str, float]:
    """In a fresh interpreter: 2 workers over the first ``n`` .npy in ``folder``; and 6 worker replacements.

    CPU seconds cover the workers only with fork (forkserver/spawn workers are not our children)."""
    from cadrecon.cad.cli import read_program
    from cadrecon.cad.mesh import BuildJob
    from cadrecon.cad.pool import WorkerPool

    tasks = [(p.stem, str(p)) for p in sorted(Path(folder).glob("*.npy"))[:n]]
    job = BuildJob(n_points=N_POINTS, require_valid=False, convert=read_program)
    start, cpu_before = time.perf_counter(), cpu_seconds()
    first = None
    ok = 0
    with WorkerPool(workers=2, timeout_s=60.0, start_method=start_method) as pool:
        for result in pool.imap_unordered(job, tasks):
            first = first or time.perf_counter() - start
            ok += result.ok
        total = time.perf_counter() - start
        pool.close()  # joins the workers, so that their CPU time is counted
        cpu = cpu_seconds() - cpu_before
        crash_start = time.perf_counter()
        crashes = list(pool.imap_unordered(operator.call, [partial(os._exit, 1)] * 6, chunk_size=1))
        replace_s = (time.perf_counter() - crash_start) / len(crashes)
    return {"n": len(tasks), "ok": ok, "first_result_s": first, "total_s": total, "cpu_s": cpu,
            "programs_per_s": len(tasks) / total, "replacement_ms": 1e3 * replace_s}


def in_fresh_interpreter(folder: Path, start_method: str, n: int) -> dict[str, float]:
    run = subprocess.run([sys.executable, __file__, "--pool-run", str(folder), start_method, str(n)],
                         capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"pool run ({start_method}) failed:\n{run.stderr}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def cli_run(folder: Path, formats: str) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as out:
        start, cpu = time.perf_counter(), cpu_seconds()
        subprocess.run([sys.executable, "-m", "cadrecon.cli", "cad", "build", str(folder), "-o", out,
                        "--format", formats, "--points", str(N_POINTS)], check=True, capture_output=True)
        wall, cpu = time.perf_counter() - start, cpu_seconds() - cpu
        report = json.loads((Path(out) / "report.json").read_text())
    n = len(report)
    return {"n": n, "ok": sum(e["status"] == "ok" for e in report.values()), "wall_s": wall, "cpu_s": cpu,
            "programs_per_s": n / wall}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synthetic", type=int, default=300, help="synthetic programs (seed 0)")
    parser.add_argument("--phase-programs", type=int, default=100, help="synthetic programs timed phase by phase")
    parser.add_argument("--pool-programs", type=int, default=100, help="synthetic programs per start method")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "kernel.md"))
    parser.add_argument("--pool-run", nargs=3, metavar=("FOLDER", "START_METHOD", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.pool_run:
        folder, start_method, n = args.pool_run
        print(json.dumps(pool_run(folder, start_method, int(n))))
        return

    load = os.getloadavg()[0]
    fixtures = fixture_sources()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        synth_s = write_synthetic(args.synthetic, folder)
        synthetic = sorted(folder.glob("*.npy"))
        phase_rows = {"DeepCAD fixtures": phases(fixtures),
                      f"synthetic (first {min(args.phase_programs, len(synthetic))})": phases(synthetic[:args.phase_programs])}
        pools = {method: in_fresh_interpreter(folder, method, args.pool_programs) for method in START_METHODS}
        clis = {formats or "(points only)": cli_run(folder, formats) for formats in ("", "step")}

    lines = [
        "# Kernel benchmark",
        "",
        f"`python benchmarks/bench_kernel.py --synthetic {args.synthetic} --phase-programs {args.phase_programs} --pool-programs {args.pool_programs}` on {platform.node()} "
        f"({platform.machine()}, {os.cpu_count()} cores, load average {load:.1f} at start: the machine is "
        f"shared, wall-clock numbers under load understate it), Python {platform.python_version()}, "
        f"{datetime.date.today().isoformat()}.",
        "",
        f"Programs: {len(fixtures)} DeepCAD fixtures (7 reference vectors + {len(fixtures) - 7} cad_json built "
        f"unquantized); {len(synthetic)} synthetic programs, seed 0 (generated in {synth_s:.0f} s, not counted).",
        "",
        "## 1. Per program, one process (mean ms of CPU time)",
        "",
        "| programs | vec/json -> geometry | build_solid (with checks) | of which: final BRepCheck | "
        "protocol mesh -> trimesh | sample 2000 | **ours: total** | DeepCAD STL round trip + sample | "
        "**DeepCAD-equivalent total** |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, t in phase_rows.items():
        ours = t["geometry"] + t["build"] + t["tessellate"] + t["sample"]
        deepcad = t["geometry"] + t["build"] - t["final_check"] + t["deepcad_stl_and_sample"]
        lines.append(f"| {name} | {t['geometry']:.1f} | {t['build']:.1f} | {t['final_check']:.1f} | "
                     f"{t['tessellate']:.1f} | {t['sample']:.1f} | **{ours:.1f}** ({1e3 / ours:.0f}/s) | "
                     f"{t['deepcad_stl_and_sample']:.1f} | **{deepcad:.1f}** ({1e3 / deepcad:.0f}/s) |")
    lines += [
        "",
        "DeepCAD-equivalent = the same OCCT build (build_solid minus its final BRepCheck; the cheaper "
        "per-face checks stay in it, which favours us slightly) + DeepCAD's CADsolid2pc (ASCII STL file, "
        "trimesh.load, sample). pythonocc itself (conda-only) is not installed here; the OCCT calls are the same.",
        "",
        f"## 2. WorkerPool, 2 workers, {min(args.pool_programs, len(synthetic))} synthetic programs, build + checks + 2000 points "
        "(fresh interpreter each)",
        "",
        "| start method | programs/s (wall, start-up included) | first result after (s) | total (s) | ok | "
        "CPU-bound rate (programs/s) | worker replacement after a crash (ms) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for method, r in pools.items():
        cpu_bound = f"{2 * r['n'] / r['cpu_s']:.1f}" if method == "fork" else "n/a"
        lines.append(f"| {method} | {r['programs_per_s']:.1f} | {r['first_result_s']:.2f} | {r['total_s']:.1f} | "
                     f"{r['ok']}/{r['n']} | {cpu_bound} | {r['replacement_ms']:.0f} |")
    lines += [
        "",
        f"## 3. `cadrecon cad build SYNTH_DIR -o OUT --points 2000 --format F` ({len(synthetic)} programs, "
        "default 2 workers, one call, wall clock with interpreter start)",
        "",
        "| --format | programs/s (wall) | wall (s) | CPU s (CLI + workers) | CPU-bound rate (programs/s) | ok |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for formats, r in clis.items():
        lines.append(f"| {formats} | {r['programs_per_s']:.1f} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                     f"{2 * r['n'] / r['cpu_s']:.1f} | {r['ok']}/{r['n']} |")
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
