"""Programs per second of the CAD representation on the DeepCAD fixtures (one process, one core).

* ``json -> vector``: read the file, ``from_dict``, ``normalized``, ``quantized``, ``to_vector``
  (what ``cadrecon cad vectorize`` does per model, and DeepCAD's ``json2vec.py`` per model);
* ``dict -> vector``: the same without file reading and JSON parsing;
* ``vector -> geometry``: ``from_vector`` + ``to_geometry`` (DeepCAD's ``vec2CADsolid`` before OCCT).

Every pass covers all fixture files (rejected/failed ones included: a batch pays for them too);
the rate is the median over ``--repeats`` passes, from this process's CPU time (the 2-core machine
is shared, so wall-clock rates under load understate it; they are reported beside).

    python benchmarks/bench_vectorize.py [--repeats 30] [--out benchmarks/results/vectorize.md]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cadrecon.cad.deepcad_io import read_cad_json  # noqa: E402
from cadrecon.cad.errors import CadError  # noqa: E402
from cadrecon.cad.sequence import CADSequence  # noqa: E402

FIXTURES = ROOT.parent / "shared" / "fixtures" / "deepcad"


def rate(run_once: Callable[[], int], repeats: int) -> tuple[float, float]:
    """Median programs/s over ``repeats`` passes: (per CPU second, per wall-clock second)."""
    cpu_rates, wall_rates = [], []
    for _ in range(repeats):
        cpu, wall = time.process_time(), time.perf_counter()
        count = run_once()
        cpu_rates.append(count / (time.process_time() - cpu))
        wall_rates.append(count / (time.perf_counter() - wall))
    return statistics.median(cpu_rates), statistics.median(wall_rates)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "vectorize.md"))
    args = parser.parse_args(argv)

    paths = sorted((FIXTURES / "cad_json").rglob("*.json"))
    dicts = [json.loads(p.read_text()) for p in paths]
    vectors = []

    def json_to_vector() -> int:
        for path in paths:
            try:
                read_cad_json(path).normalized().quantized().to_vector()
            except CadError:
                pass
        return len(paths)

    def dict_to_vector() -> int:
        vectors.clear()
        for data in dicts:
            try:
                vectors.append(CADSequence.from_dict(data).normalized().quantized().to_vector())
            except CadError:
                pass
        return len(dicts)

    def vector_to_geometry() -> int:
        for vec in vectors:
            CADSequence.from_vector(vec).to_geometry()
        return len(vectors)

    results = [("json file -> vector", *rate(json_to_vector, args.repeats)),
               ("dict -> vector", *rate(dict_to_vector, args.repeats)),
               ("vector -> geometry", *rate(vector_to_geometry, args.repeats))]
    rows = float(np.mean([len(v) for v in vectors]))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        "# Vectorize benchmark",
        "",
        f"`python benchmarks/bench_vectorize.py --repeats {args.repeats}` on {platform.node()} "
        f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average {load:.1f} at start), "
        f"Python {platform.python_version()}, numpy {np.__version__}, {datetime.date.today().isoformat()}.",
        "",
        f"DeepCAD fixtures: {len(paths)} cad_json files ({len(vectors)} convert, mean {rows:.1f} rows); "
        "one process, median of the passes.",
        "",
        "| step | programs/s (CPU time) | ms/program (CPU) | programs/s (wall clock) |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {name} | {cpu:.0f} | {1000 / cpu:.2f} | {wall:.0f} |" for name, cpu, wall in results]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
