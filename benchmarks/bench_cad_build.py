"""Synthetic programs: how fast they are made and built, and what they are made of.

1. Generation: ``generate_programs(N, seed=0, workers=2)`` (design, encode, kernel check of every
   step, redraws included), wall clock; and the CPU time per accepted program in one process.
2. ``cadrecon cad build DIR -o OUT --format "" --points 2000 --workers 2`` over the N programs
   (STEP and mesh export off): ``--calls`` calls, each timed by wall clock with interpreter start-up
   and imports, with the CPU seconds of the call and its workers and the CPU steal meanwhile.
3. One process: build + validate + sample 2000 protocol points per program (``BuildJob``, as a
   build worker runs it), CPU and wall time.
4. ``cadrecon cad stats``: 1000 synthetic programs (seed 0, default preset) beside the 21 DeepCAD
   fixture models, and the quickstart preset.

The machine is shared, so wall-clock rates depend on its load; "CPU-bound" rates are programs per
CPU second (times 2 for the two workers), what two otherwise idle cores would give.

    python benchmarks/bench_cad_build.py [--n 300] [--stats-n 1000] [--out benchmarks/results/synth.md]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FIXTURE_JSON = ROOT.parent / "shared" / "fixtures" / "deepcad" / "cad_json"
N_POINTS = 2000


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def generate(n: int, folder: Path, preset: str = "default") -> float:
    """N programs (seed 0) as ``folder/<name>.npy``; returns the wall seconds."""
    from cadrecon.cad.synth import SynthConfig, generate_programs

    folder.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for data_id, vec in generate_programs(n, seed=0, config=SynthConfig.preset(preset), workers=2):
        np.save(folder / f"{data_id.split('/')[-1]}.npy", vec)
    return time.perf_counter() - start


def generation_cpu_ms(n: int) -> tuple[float, float]:
    """(CPU ms per accepted program, draws per program) of the first ``n`` programs, in this process."""
    from cadrecon.cad.synth import synthesize_many

    start = time.process_time()
    draws = sum(program.attempts for program in synthesize_many(n, seed=0, workers=1))
    return (time.process_time() - start) / n * 1e3, draws / n


def cpu_ticks() -> tuple[int, int]:
    """(all, steal) jiffies of the machine's CPUs so far (``/proc/stat``; (0, 0) elsewhere)."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return sum(fields[:8]), fields[7] if len(fields) > 7 else 0


def cli_build(folder: Path, out: Path) -> dict[str, float]:
    """One ``cadrecon cad build`` call: wall and CPU seconds (the call and its workers), and the
    share of the machine's CPU time the hypervisor gave to other guests meanwhile (steal): on a
    shared VM that, not the code, decides how far the wall rate falls below the CPU-bound one."""
    command = ["cadrecon", "cad", "build", str(folder), "-o", str(out), "--format", "", "--points", str(N_POINTS),
               "--workers", "2"]
    ticks, cpu, start = cpu_ticks(), children_cpu_s(), time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = cpu_ticks()
    steal = (after[1] - ticks[1]) / max(1, after[0] - ticks[0])
    points = len(list(out.glob("*_points.ply")))
    return {"wall_s": wall, "cpu_s": children_cpu_s() - cpu, "programs_with_points": points, "steal": steal}


def in_process_build(paths: list[Path]) -> dict[str, float]:
    """Build + validate + 2000-point sample per program in this process (``BuildJob``)."""
    from cadrecon.cad.cli import read_program
    from cadrecon.cad.mesh import BuildJob

    job = BuildJob(n_points=N_POINTS, seed=0, require_valid=True, convert=read_program)
    job(("warm-up", str(paths[0])))
    cpu, wall = time.process_time(), time.perf_counter()
    for path in paths:
        summary = job((path.stem, str(path)))
        assert summary.reason is None and summary.points.shape == (N_POINTS, 3)
    return {"wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}


def stats_table(folder: Path, *sources: str) -> str:
    """What ``cadrecon cad stats SRC... --per-source --markdown`` prints, run in ``folder`` (the
    column names are the SRC arguments)."""
    command = ["cadrecon", "cad", "stats", *sources, "--per-source", "--markdown"]
    return subprocess.run(command, check=True, capture_output=True, text=True, cwd=folder).stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=300, help="synthetic programs built (seed 0)")
    parser.add_argument("--stats-n", type=int, default=1000, help="synthetic programs in the statistics")
    parser.add_argument("--cpu-n", type=int, default=50, help="programs generated in one process for CPU time")
    parser.add_argument("--calls", type=int, default=3, help="repeats of the timed cadrecon cad build call")
    parser.add_argument("--out", default=None, help="write the markdown report here")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = Path(tmp)
        build_dir = tmp_dir / "build"
        generation_s = generate(args.n, build_dir)
        cpu_ms, draws = generation_cpu_ms(args.cpu_n)
        calls = [cli_build(build_dir, tmp_dir / f"built_{i}") for i in range(args.calls)]
        cli = min(calls, key=lambda c: c["wall_s"])  # the fastest call
        single = in_process_build(sorted(build_dir.glob("*.npy")))
        stats_name, quick_name = f"synth_default_{args.stats_n}", f"synth_quickstart_{args.stats_n}"
        stats_s = generate(args.stats_n, tmp_dir / stats_name)
        quick_s = generate(args.stats_n, tmp_dir / quick_name, preset="quickstart")
        (tmp_dir / "deepcad_fixtures").symlink_to(FIXTURE_JSON, target_is_directory=True)
        table = stats_table(tmp_dir, stats_name, "deepcad_fixtures")
        quick_table = stats_table(tmp_dir, quick_name)

    n = args.n
    load = os.getloadavg()
    lines = [
        "# Synthetic programs: generation, build throughput, statistics",
        "",
        f"`python benchmarks/bench_cad_build.py --n {n} --stats-n {args.stats_n}` on {platform.node()}, "
        f"{os.cpu_count()} cores ({platform.processor() or platform.machine()}), "
        f"{datetime.date.today().isoformat()}; load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
        "(the machine is shared: wall-clock rates depend on it, CPU-bound rates much less).",
        "",
        "Presets (`SynthConfig.preset(name)`, `cadrecon cad synth --preset NAME`): `default` draws 1-6 "
        "sketch-extrude steps, 0-4 holes in the base profile, 14 outline families (rectangles, rounded and "
        "chamfered rectangles, slots, circles, polygons, L/T/U/plus shapes, arches, gables, trapezoids, half "
        "discs), all six axis planes and 15% rotated ones; `quickstart` draws 1-2 steps (a join or a cut), 0-2 "
        "holes, five outline families, the three standard planes and sizes on a coarser grid (1/16 instead of "
        "1/32 of the unit), for a model trained on a CPU in minutes.",
        "",
        "## Generation (`cadrecon.cad.synth`, default preset, seed 0)",
        "",
        "| what | result |",
        "|---|---:|",
        f"| {n} programs, `generate_programs(workers=2)`, wall | {generation_s:.1f} s = {n / generation_s:.1f} programs/s |",
        f"| {args.stats_n} programs, same, wall | {stats_s:.1f} s = {args.stats_n / stats_s:.1f} programs/s |",
        f"| {args.stats_n} quickstart programs, same, wall | {quick_s:.1f} s = {args.stats_n / quick_s:.1f} programs/s |",
        f"| CPU per accepted program, one process (first {args.cpu_n}) | {cpu_ms:.0f} ms "
        f"({draws:.2f} draws each; CPU-bound on 2 cores: {2000 / cpu_ms:.1f} programs/s) |",
        "",
        f"## Build: {n} synthetic programs, 2000 protocol points each, no STEP/mesh export",
        "",
        "| what | wall | CPU | rate (wall) | rate (CPU-bound, 2 cores) |",
        "|---|---:|---:|---:|---:|",
        *[f"| `cadrecon cad build DIR -o OUT --format \"\" --points 2000 --workers 2`, call {i + 1} of {len(calls)} "
          f"(start-up included; CPU steal {100 * c['steal']:.0f}%) | {c['wall_s']:.1f} s | {c['cpu_s']:.1f} s | "
          f"{n / c['wall_s']:.1f} programs/s | {2 * n / c['cpu_s']:.1f} programs/s |" for i, c in enumerate(calls)],
        f"| one process: build + validate + sample 2000 points (`BuildJob`) | {single['wall_s']:.1f} s | "
        f"{single['cpu_s']:.1f} s | {n / single['wall_s']:.1f} programs/s | "
        f"{n / single['cpu_s']:.1f} programs/s per core |",
        "",
        f"The fastest call wrote points for {cli['programs_with_points']} of {n} programs. Target: 20 programs/s "
        "from one `cadrecon cad build` call. Steal: the share of the machine's CPU time that its hypervisor "
        "gave to other guests during the call (`/proc/stat`); the wall rate falls below the CPU-bound one by "
        "about that much plus the serial start-up (importing OCP and trimesh, ~2.4 s).",
        "",
        f"## `cadrecon cad stats synth_default_{args.stats_n} deepcad_fixtures --per-source --markdown`",
        "",
        f"synth_default_{args.stats_n}: `cadrecon cad synth -n {args.stats_n} --seed 0` (default preset); "
        "deepcad_fixtures: `../shared/fixtures/deepcad/cad_json` (24 files: 21 vectorize, 3 are rejected or "
        "fail as in DeepCAD and are not counted).",
        "",
        table,
        "",
        f"## `cadrecon cad stats synth_quickstart_{args.stats_n} --per-source --markdown` (`--preset quickstart`, seed 0)",
        "",
        quick_table,
        "",
    ]
    report = "\n".join(lines)
    print(report)
    if args.out:
        Path(args.out).write_text(report)


if __name__ == "__main__":
    main()
