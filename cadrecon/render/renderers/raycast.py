"""Exact pinhole ray casting with trimesh + embree: no system libraries, the reference renderer.

One ray per pixel centre (integer pixel coordinates, OpenCV convention); the first triangle hit
gives the mask, its plane gives the exact camera-z depth, and its normal the flat shading.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from cadrecon.render.renderers.base import RENDERERS, RenderResult, Shading, check_render_inputs

if TYPE_CHECKING:
    import trimesh


@RENDERERS.register("raycast")
class RaycastRenderer:
    """CPU ray caster (embree through trimesh); about 14 views/s at 512^2 on two cores."""

    name = "raycast"

    def __init__(self, shading: Shading = Shading()) -> None:
        self.shading = shading

    def render(
        self,
        mesh: "trimesh.Trimesh",
        intrinsics: np.ndarray,
        extrinsics: np.ndarray,
        size: Sequence[int],
    ) -> RenderResult:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        intrinsics, extrinsics, (height, width) = check_render_inputs(mesh, intrinsics, extrinsics, size)
        views = len(extrinsics)
        intersector = RayMeshIntersector(mesh)
        triangles = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
        face_normals = np.asarray(mesh.face_normals, dtype=np.float64)  # (F, 3)
        # Plane offsets n . v0 of every face, for the exact ray parameter of a hit.
        plane_offsets = np.einsum("fi,fi->f", face_normals, triangles[:, 0])
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)

        rgb = np.full((views, height, width, 3), 255, dtype=np.uint8)
        depth = np.zeros((views, height, width), dtype=np.float32)
        mask = np.zeros((views, height, width), dtype=bool)
        for view in range(views):
            rotation, translation = extrinsics[view, :, :3], extrinsics[view, :, 3]
            fx, fy = intrinsics[view, 0, 0], intrinsics[view, 1, 1]
            cx, cy = intrinsics[view, 0, 2], intrinsics[view, 1, 2]
            # Camera-frame directions with z = 1, so the ray parameter of a hit is its camera z.
            directions_camera = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
            directions = directions_camera @ rotation  # (H*W, 3): R^T d for each row d
            eye = -rotation.T @ translation
            hit_face = intersector.intersects_first(np.broadcast_to(eye, directions.shape), directions)  # (H*W,)
            hit = hit_face >= 0
            normals = face_normals[hit_face[hit]]
            ray_parameter = (plane_offsets[hit_face[hit]] - normals @ eye) / np.einsum(
                "ni,ni->n", normals, directions[hit]
            )
            view_mask = mask[view].reshape(-1)
            view_mask[hit] = True
            depth[view].reshape(-1)[hit] = ray_parameter
            colors = self.shading.colors(normals @ rotation.T)
            rgb[view].reshape(-1, 3)[hit] = np.round(255.0 * colors).astype(np.uint8)
        return RenderResult(rgb=rgb, depth=depth, mask=mask, renderer=self.name)
