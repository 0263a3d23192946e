"""Point clouds as DeepCAD stores and compares them.

Files: DeepCAD's ``utils/pc_utils.write_ply`` (plyfile, binary little-endian, one ``vertex``
element with float32 x, y, z and the element comment ``vertices``); ``write_point_cloud`` writes
the same bytes. Distance: ``evaluation/evaluate_ae_cd.py``'s ``chamfer_dist`` (squared nearest
neighbour distances, mean per direction, the two means summed: no sqrt, no halving).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from cadrecon.cad.errors import CadError

NORMALIZE_ABOVE = 2.0  # evaluate_ae_cd.py rescales a prediction only when max |coord| exceeds this


class PointCloudError(CadError):
    """A point cloud file or array that cannot be used (unreadable, wrong shape, empty)."""


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise PointCloudError(f"{what}: expected a non-empty (N, 3) array, got shape {points.shape}")
    return points


def write_point_cloud(path: str | Path, points: np.ndarray) -> None:
    """(N, 3) points -> binary PLY of float32 vertices, byte for byte as DeepCAD's ``write_ply``."""
    points = _as_points(points, str(path)).astype("<f4")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\ncomment vertices\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(points.tobytes())


def read_point_cloud(path: str | Path) -> np.ndarray:
    """The vertices of a PLY file -> (N, 3) float32, as DeepCAD's ``read_ply`` returns them.

    Any PLY trimesh reads is accepted (ASCII or binary, extra properties, a mesh's vertices).
    """
    try:
        loaded = trimesh.load(str(path), file_type="ply", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many unrelated types on bad files
        raise PointCloudError(f"cannot read point cloud {path}: {exc}") from exc
    return _as_points(np.asarray(loaded.vertices), str(path)).astype(np.float32)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """DeepCAD's Chamfer distance: mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2."""
    a = _as_points(a, "first point cloud").astype(np.float64)
    b = _as_points(b, "second point cloud").astype(np.float64)
    a_to_b, _ = cKDTree(b).query(a, k=1)
    b_to_a, _ = cKDTree(a).query(b, k=1)
    return float(np.mean(a_to_b ** 2) + np.mean(b_to_a ** 2))


def normalize_prediction(points: np.ndarray) -> np.ndarray:
    """DeepCAD's ``normalize_pc`` as the evaluation applies it: divide by max |coord| only when
    that exceeds 2 (a prediction far out of the normalized frame), otherwise leave it unchanged."""
    points = _as_points(points, "point cloud")
    scale = float(np.max(np.abs(points)))
    return points / scale if scale > NORMALIZE_ABOVE else points


def subsample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` distinct points drawn without replacement, seeded (DeepCAD draws the 2000 GT points
    out of the 8096 stored with an unseeded ``random.sample``)."""
    points = _as_points(points, "point cloud")
    if n > len(points):
        raise PointCloudError(f"cannot draw {n} points out of {len(points)}")
    return points[np.random.default_rng(seed).choice(len(points), size=n, replace=False)]
