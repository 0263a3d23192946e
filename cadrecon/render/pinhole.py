"""Pinhole cameras in numpy: intrinsics from a field of view, look-at extrinsics, projection.

Conventions (docs/formats.md §3): OpenCV axes (x right, y down, z forward); extrinsics are
camera-from-world ``[R|t]`` (3x4); intrinsics are in pixels, and integer pixel coordinates are
pixel centres, so pixel (u, v) covers [u - 0.5, u + 0.5) x [v - 0.5, v + 0.5). The principal point
of the cameras made here is (W/2, H/2), the point VGGT's pose decoding assumes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def intrinsics_from_fov(fov_h_deg: float, image_size_hw: Sequence[int]) -> np.ndarray:
    """Square-pixel intrinsics (3, 3) with vertical field of view ``fov_h_deg`` for an (H, W) image."""
    height, width = image_size_hw
    if not 0.0 < fov_h_deg < 180.0:
        raise ValueError(f"vertical field of view must be in (0, 180) degrees, got {fov_h_deg}")
    focal = (height / 2.0) / np.tan(np.radians(fov_h_deg) / 2.0)
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(
    eyes: np.ndarray, target: np.ndarray, up: Sequence[float] = (0.0, 0.0, 1.0), roll_deg: np.ndarray | None = None
) -> np.ndarray:
    """Camera-from-world extrinsics (V, 3, 4) of cameras at ``eyes`` (V, 3) looking at ``target`` (3,).

    The image's "up" (-y) is the projection of ``up`` onto the image plane, then the camera is
    rolled by ``roll_deg`` (V,) about its viewing axis (positive turns the image content clockwise).
    """
    eyes = np.asarray(eyes, dtype=np.float64).reshape(-1, 3)
    forward = np.asarray(target, dtype=np.float64) - eyes  # (V, 3)
    forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right_norm = np.linalg.norm(right, axis=-1, keepdims=True)
    if (right_norm < 1e-9).any():
        raise ValueError("a camera looks along the up vector; its image orientation is undefined")
    right /= right_norm
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward], axis=-2)  # (V, 3, 3): rows are the camera axes
    if roll_deg is not None:
        angle = np.radians(np.asarray(roll_deg, dtype=np.float64))
        cos, sin, zero, one = np.cos(angle), np.sin(angle), np.zeros_like(angle), np.ones_like(angle)
        roll = np.stack([cos, -sin, zero, sin, cos, zero, zero, zero, one], axis=-1).reshape(-1, 3, 3)
        rotation = roll @ rotation
    translation = -np.einsum("vij,vj->vi", rotation, eyes)  # (V, 3)
    return np.concatenate([rotation, translation[..., None]], axis=-1)


def project_points(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) into V cameras: pixels (V, N, 2) and camera-z depths (V, N)."""
    intrinsics = np.asarray(intrinsics).reshape(-1, 3, 3)
    extrinsics = np.asarray(extrinsics).reshape(-1, 3, 4)
    camera = np.einsum("vij,nj->vni", extrinsics[..., :3], points) + extrinsics[:, None, :, 3]  # (V, N, 3)
    depth = camera[..., 2]
    pixels = np.einsum("vij,vnj->vni", intrinsics, camera)
    return pixels[..., :2] / depth[..., None], depth


def bounding_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """A sphere (centre (3,), radius) enclosing ``points`` (N, 3), centred on their bounding box."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or not np.isfinite(points).all():
        raise ValueError("a bounding sphere needs at least one point and only finite coordinates")
    center = (points.min(axis=0) + points.max(axis=0)) / 2.0
    return center, float(np.linalg.norm(points - center, axis=-1).max())
