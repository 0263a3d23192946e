"""What a set of CAD programs is made of: command, curve, loop, extrusion, boolean and extent
distributions, and a plain-text table that sets several sets side by side.

Statistics are read from the rows of each (N, 17) vector (up to its first EOS), as DeepCAD's
decoder splits them: an Ext row closes a sketch-extrude block, a SOL row starts a loop. Vectors
that do not decode (``CADSequence.from_vector`` raises) are counted as invalid, not read.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cadrecon.cad.constants import (
    ALL_COMMANDS,
    ARC_IDX,
    CIRCLE_IDX,
    EOS_IDX,
    EXT_IDX,
    EXTENT_TYPE,
    EXTRUDE_OPERATIONS,
    LINE_IDX,
    MAX_TOTAL_LEN,
    SOL_IDX,
)
from cadrecon.cad.errors import CadError
from cadrecon.cad.sequence import CADSequence

CURVE_NAMES = {LINE_IDX: "Line", ARC_IDX: "Arc", CIRCLE_IDX: "Circle"}
BOOLEAN_NAMES = [name.removesuffix("FeatureOperation") for name in EXTRUDE_OPERATIONS]
EXTENT_NAMES = [name.removesuffix("FeatureExtentType") for name in EXTENT_TYPE]
_B, _U = 15, 16  # columns of the boolean and the extent type in a row
_THETA, _GAMMA = 6, 8

# Histogram bins: (label, low, high) inclusive.
LENGTH_BINS = [(f"{a}-{b}", a, b) for a, b in ((1, 10), (11, 20), (21, 30), (31, 40), (41, 50), (51, MAX_TOTAL_LEN))]
CURVE_BINS = [("1", 1, 1), ("2", 2, 2), ("3", 3, 3), ("4", 4, 4), ("5-8", 5, 8), ("9-14", 9, 14)]
LOOP_BINS = [(str(k), k, k) for k in range(1, 6)] + [("6+", 6, 10 ** 6)]
EXTRUSION_BINS = [(str(k), k, k) for k in range(1, 6)] + [("6-10", 6, 10)]


def _binned(values: Iterable[int], bins: Sequence[tuple[str, int, int]]) -> dict[str, int]:
    counts = {label: 0 for label, _, _ in bins}
    for value in values:
        for label, low, high in bins:
            if low <= value <= high:
                counts[label] += 1
                break
    return counts


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def program_stats(vectors: Iterable[np.ndarray]) -> dict[str, Any]:
    """Counts and distributions over ``vectors`` (int (N, 17) programs, padded or not).

    Keys: ``programs``, ``invalid`` (vectors that do not decode), ``unique_programs``,
    ``unique_command_sequences``; ``commands`` (rows per command, EOS once per program),
    ``curves``; per-program ``extrusions`` and ``length`` (rows incl. EOS), per-profile ``loops``,
    per-loop ``curves_per_loop`` (each a histogram ``*_hist`` and a mean ``*_mean``);
    ``booleans`` and ``extents`` (per Ext row); ``axis_aligned_planes`` (share of Ext rows whose
    plane codes are all multiples of 64, i.e. world-axis planes).
    """
    commands: Counter = Counter()
    booleans: Counter = Counter()
    extents: Counter = Counter()
    extrusions, lengths, loops_per_profile, curves_per_loop = [], [], [], []
    unique_programs, unique_commands = set(), set()
    axis_aligned = n_ext = invalid = n = 0
    for vec in vectors:
        try:
            CADSequence.from_vector(vec)
        except CadError:
            invalid += 1
            continue
        n += 1
        rows = np.asarray(vec).astype(np.int64)
        eos = np.flatnonzero(rows[:, 0] == EOS_IDX)
        rows = rows[:eos[0]] if eos.size else rows
        # Rows after the last Ext are ignored by the decoder; so are they here.
        ext_rows = np.flatnonzero(rows[:, 0] == EXT_IDX)
        rows = rows[:ext_rows[-1] + 1]
        unique_programs.add(rows.tobytes())
        unique_commands.add(rows[:, 0].tobytes())
        commands.update(int(c) for c in rows[:, 0])
        commands[EOS_IDX] += 1
        lengths.append(len(rows) + 1)
        extrusions.append(len(ext_rows))
        start = 0
        for end in ext_rows:
            block = rows[start:end]
            sol = np.flatnonzero(block[:, 0] == SOL_IDX).tolist() + [len(block)]
            loop_sizes = [b - a - 1 for a, b in zip(sol[:-1], sol[1:]) if b - a > 1]
            loops_per_profile.append(len(loop_sizes))
            curves_per_loop += loop_sizes
            ext = rows[end]
            booleans[int(ext[_B])] += 1
            extents[int(ext[_U])] += 1
            axis_aligned += int(np.all(ext[_THETA:_GAMMA + 1] % 64 == 0))
            n_ext += 1
            start = end + 1
    n_curves = sum(commands[c] for c in CURVE_NAMES)
    return {
        "programs": n,
        "invalid": invalid,
        "unique_programs": len(unique_programs),
        "unique_command_sequences": len(unique_commands),
        "commands": {name: commands[i] for i, name in enumerate(ALL_COMMANDS)},
        "curves": {name: commands[i] for i, name in CURVE_NAMES.items()},
        "curves_total": n_curves,
        "extrusions_hist": _binned(extrusions, EXTRUSION_BINS),
        "extrusions_mean": _mean(extrusions),
        "loops_hist": _binned(loops_per_profile, LOOP_BINS),
        "loops_mean": _mean(loops_per_profile),
        "curves_per_loop_hist": _binned(curves_per_loop, CURVE_BINS),
        "curves_per_loop_mean": _mean(curves_per_loop),
        "length_hist": _binned(lengths, LENGTH_BINS),
        "length_mean": _mean(lengths),
        "length_max": max(lengths, default=0),
        "booleans": {name: booleans[i] for i, name in enumerate(BOOLEAN_NAMES)},
        "extents": {name: extents[i] for i, name in enumerate(EXTENT_NAMES)},
        "extrusions_total": n_ext,
        "axis_aligned_planes": axis_aligned / n_ext if n_ext else float("nan"),
    }


# ------------------------------------------------------------------------------ sources
PathLike = str | os.PathLike


def read_vector(path: PathLike) -> np.ndarray:
    """The program of one file: ``.npy`` (an (N, 17) array), ``.h5`` (DeepCAD ``cad_vec``) or
    ``.json`` (DeepCAD ``cad_json``, vectorized as json2vec does). CadError otherwise."""
    from cadrecon.cad.deepcad_io import read_cad_json, read_vector_file

    if Path(path).suffix.lower() == ".json":
        return read_cad_json(path).normalized().quantized().to_vector()
    return read_vector_file(path)


def read_vectors(paths: Iterable[PathLike]) -> tuple[list[np.ndarray], dict[str, dict[str, str | None]]]:
    """The vectors of ``paths`` and, per file that gave none, its status (rejected / failed)
    and reason, as ``cadrecon cad vectorize`` reports them."""
    vectors: list[np.ndarray] = []
    problems: dict[str, dict[str, str | None]] = {}
    for path in paths:
        try:
            vectors.append(read_vector(path))
        except CadError as error:
            problems[str(path)] = {"status": error.status, "reason": error.reason}
        except Exception as error:  # noqa: BLE001 - one unreadable file never stops the statistics
            problems[str(path)] = {"status": "failed", "reason": f"{type(error).__name__}: {error}"}
    return vectors, problems


# -------------------------------------------------------------------------------- table
def _share(count: int, total: int) -> str:
    return f"{100.0 * count / total:.1f}%" if total else "-"


def _rows(stats: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(label, value) lines of one set's table column."""
    programs, curves, ext = stats["programs"], stats["curves_total"], stats["extrusions_total"]
    profiles = sum(stats["loops_hist"].values())
    loops = sum(stats["curves_per_loop_hist"].values())
    rows = [("programs", str(programs)), ("  invalid (not counted)", str(stats["invalid"])),
            ("  distinct programs", str(stats["unique_programs"])),
            ("  distinct command sequences", str(stats["unique_command_sequences"])),
            ("rows per program (incl. EOS), mean", f"{stats['length_mean']:.1f}"),
            ("  max", str(stats["length_max"]))]
    rows += [(f"  {label}", _share(count, programs)) for label, count in stats["length_hist"].items()]
    total_rows = sum(stats["commands"].values())
    rows.append(("commands (share of rows)", ""))
    rows += [(f"  {name}", _share(count, total_rows)) for name, count in stats["commands"].items()]
    rows.append(("curves (share of curves)", ""))
    rows += [(f"  {name}", _share(count, curves)) for name, count in stats["curves"].items()]
    rows.append(("extrusions per program, mean", f"{stats['extrusions_mean']:.2f}"))
    rows += [(f"  {label}", _share(count, programs)) for label, count in stats["extrusions_hist"].items()]
    rows.append(("loops per profile, mean", f"{stats['loops_mean']:.2f}"))
    rows += [(f"  {label}", _share(count, profiles)) for label, count in stats["loops_hist"].items()]
    rows.append(("curves per loop, mean", f"{stats['curves_per_loop_mean']:.2f}"))
    rows += [(f"  {label}", _share(count, loops)) for label, count in stats["curves_per_loop_hist"].items()]
    rows.append(("booleans (share of extrusions)", ""))
    rows += [(f"  {name}", _share(count, ext)) for name, count in stats["booleans"].items()]
    rows.append(("extent types (share of extrusions)", ""))
    rows += [(f"  {name}", _share(count, ext)) for name, count in stats["extents"].items()]
    share = stats["axis_aligned_planes"]
    rows.append(("axis-aligned sketch planes", "-" if share != share else f"{100.0 * share:.1f}%"))
    return rows


def format_stats(columns: Sequence[tuple[str, Mapping[str, Any]]], markdown: bool = False) -> str:
    """A table of ``program_stats`` results, one column per (name, stats), plain text or markdown."""
    labelled = [_rows(stats) for _, stats in columns]
    labels = [label for label, _ in labelled[0]]
    names = [name for name, _ in columns]
    values = [[value for _, value in rows] for rows in labelled]
    if markdown:
        def cell(label: str) -> str:
            return "&nbsp;&nbsp;" + label.strip() if label.startswith("  ") else label

        lines = ["| | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
        lines += ["| " + cell(label) + " | " + " | ".join(column[i] for column in values) + " |"
                  for i, label in enumerate(labels)]
        return "\n".join(lines)
    width = max(len(label) for label in labels) + 2
    widths = [max(len(name), *(len(v) for v in column)) + 2 for name, column in zip(names, values)]
    header = " " * width + "".join(name.rjust(w) for name, w in zip(names, widths))
    lines = [header] + [label.ljust(width) + "".join(column[i].rjust(w) for column, w in zip(values, widths))
                        for i, label in enumerate(labels)]
    return "\n".join(lines)
