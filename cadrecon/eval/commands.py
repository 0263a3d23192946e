"""``cadrecon eval``: evaluation protocols on prediction folders."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, Optional

from cadrecon.cad.constants import N_POINTS_EVAL
from cadrecon.errors import check_output_file, strict_json_value


def deepcad(results: str, gt_pc: Optional[str] = None, output: Optional[str] = None, workers: int = 2,
            seed: int = 0, timeout: float = 60.0, points: int = N_POINTS_EVAL) -> Dict[str, Any]:
    """DeepCAD's autoencoding protocol on a result folder of ``<id>_vec.h5`` files.

    ACC_cmd and ACC_param always (``evaluate_ae_acc.py``); with GT_PC, a root of GT point clouds
    in DeepCAD's ``pc_cad/<bucket>/<id>.ply`` layout, also the Chamfer distance (mean,
    10%-trimmed mean, median) and the invalid ratio (``evaluate_ae_cd.py``), built with WORKERS
    processes (TIMEOUT seconds per shape) and seeded with SEED. The JSON goes to OUTPUT, with the
    summary on stdout; without OUTPUT the JSON goes to stdout and the summary to stderr.
    """
    from cadrecon.eval.deepcad import evaluate_results, format_report

    if output is not None:  # before the work: a mistyped -o must not cost the evaluation
        check_output_file(output, "-o file")
    report = evaluate_results(results, gt_pc, n_points=points, seed=seed, workers=workers, timeout_s=timeout)
    text = json.dumps(strict_json_value(report), indent=2, allow_nan=False)
    if output is None:
        print(format_report(report), file=sys.stderr)
        print(text)
    else:
        path = Path(output)
        path.write_text(text + "\n")
        print(format_report(report))
        print(f"-> {path}")
    return report


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this group's commands to ``cadrecon eval``."""
    parser = subparsers.add_parser("deepcad", help="DeepCAD protocol (ACC, Chamfer, invalid ratio) on a result folder",
                                   description=deepcad.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="folder of <id>_vec.h5 files (out_vec, gt_vec)")
    parser.add_argument("--gt-pc", dest="gt_pc", default=None,
                        help="GT point-cloud root, DeepCAD's pc_cad/<bucket>/<id>.ply layout (enables CD)")
    parser.add_argument("-o", "--output", default=None, help="JSON file to write (default: JSON on stdout)")
    parser.add_argument("--workers", type=int, default=2, help="build processes (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="point sampling seed (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per shape (default: %(default)s)")
    parser.add_argument("--points", type=int, default=N_POINTS_EVAL,
                        help="points per side of the Chamfer distance (default: %(default)s)")
    parser.set_defaults(run=deepcad)
