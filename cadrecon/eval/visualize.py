"""Pictures of programs: a solid rendered from a camera of its sample, for reports and previews."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def program_mesh(vec: np.ndarray):
    """A quantized (N, 17) program -> its solid's fine trimesh, or None if it does not build."""
    from cadrecon.cad.errors import CadError
    from cadrecon.cad.kernel import build_solid
    from cadrecon.cad.mesh import FINE_TESSELLATION, tessellate
    from cadrecon.cad.sequence import CADSequence

    try:
        result = build_solid(CADSequence.from_vector(np.asarray(vec)).to_geometry())
        if result.shape is None:
            return None
        mesh = tessellate(result.shape, FINE_TESSELLATION)
    except (CadError, ValueError):
        return None
    return mesh if len(mesh.faces) else None


def render_mesh(mesh, intrinsics: np.ndarray, extrinsics: np.ndarray, size: Sequence[int],
                renderer=None) -> np.ndarray:
    """One RGB view (H, W, 3) uint8 of ``mesh`` from a (3,3) K and a (3,4) camera-from-world."""
    from cadrecon.render import build_renderer

    renderer = renderer or build_renderer("egl")
    result = renderer.render(mesh, np.asarray(intrinsics)[None], np.asarray(extrinsics)[None], tuple(size))
    return result.rgb[0]


def render_program(vec: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, size: Sequence[int],
                   renderer=None) -> np.ndarray | None:
    """The program's solid seen from the given camera, or None when the program is invalid."""
    mesh = program_mesh(vec)
    return None if mesh is None else render_mesh(mesh, intrinsics, extrinsics, size, renderer)
