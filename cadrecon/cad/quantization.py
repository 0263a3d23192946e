"""DeepCAD's 256-level quantization of every program argument, and its inverse.

Each formula is written with the same operations in the same order as DeepCAD's
``numericalize`` / ``denumericalize`` (``cadlib/extrude.py``, ``curves.py``), so codes and decoded
values are bit-identical: ``numpy.round`` (half to even), clip to [0, 255], int64.
"""

from __future__ import annotations

import numpy as np

from cadrecon.cad.constants import ARGS_DIM, NORM_FACTOR
from cadrecon.cad.errors import MalformedSource

N_LEVELS = ARGS_DIM  # 256
CODE_MAX = N_LEVELS - 1

# The 2-D sketch canvas: each profile is scaled so that its start point sits at the centre and
# its bounding square (centred on the start point) has half-width 95 = 256 / 2 * 0.75 - 1.
CANVAS_SIZE = 256
CANVAS_CENTER = np.array((CANVAS_SIZE / 2, CANVAS_SIZE / 2))  # (128., 128.)
CANVAS_HALF_EXTENT = CANVAS_SIZE / 2 * NORM_FACTOR - 1  # 95.0


def to_code(value, low: int = 0) -> np.ndarray:
    """Round half to even and clip to [low, 255]; canvas coordinates are already in code units."""
    value = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(value)):
        # DeepCAD would cast NaN to a garbage integer; a NaN here means a degenerate source.
        raise MalformedSource(f"non-finite value {value} cannot be quantized")
    return np.round(value).clip(min=low, max=CODE_MAX).astype(np.int64)


def angle_to_code(angle):
    """Plane angles theta, phi, gamma in [-pi, pi]; pi itself maps to 256 and is clipped to 255."""
    return to_code((np.asarray(angle, dtype=float) / np.pi + 1.0) / 2 * N_LEVELS)


def code_to_angle(code):
    return (np.asarray(code, dtype=float) / N_LEVELS * 2 - 1.0) * np.pi


def position_to_code(value):
    """Sketch position px, py, pz and extents e1, e2, all in [-1, 1] after normalization."""
    return to_code((np.asarray(value, dtype=float) + 1.0) / 2 * N_LEVELS)


def code_to_position(code):
    return np.asarray(code, dtype=float) / N_LEVELS * 2 - 1.0


def size_to_code(value):
    """Sketch size s in [0, 2]: no +1 offset, unlike positions."""
    return to_code(np.asarray(value, dtype=float) / 2 * N_LEVELS)


def code_to_size(code):
    return np.asarray(code, dtype=float) / N_LEVELS * 2


def sweep_to_code(angle):
    """An arc's start or end angle in [0, 2 pi)."""
    return to_code(np.asarray(angle, dtype=float) / (2 * np.pi) * N_LEVELS)


def code_to_sweep(code):
    return np.asarray(code, dtype=float) / N_LEVELS * 2 * np.pi
