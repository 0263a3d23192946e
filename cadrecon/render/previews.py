"""Preview pictures of CAD programs: two shaded views of each solid, for looking at a program set."""

from __future__ import annotations

from pathlib import Path

import numpy as np

PREVIEW_FOV_DEG = 30.0
# (azimuth, elevation) in degrees of the two views: from above-front and from below-behind, so a
# feature on either side of a plate shows in one of them.
PREVIEW_VIEWS_DEG = ((35.0, 30.0), (215.0, -30.0))


def write_preview(vec: np.ndarray, path: Path, size: int = 256, renderer=None) -> str:
    """``path`` (PNG, (size, 2 * size)): the two views of the quantized (N, 17) program ``vec``
    side by side, each framing the solid's bounding sphere. Returns the renderer that drew them
    (EGL, or the ray caster where EGL is missing); raises the kernel's error for a program that
    does not build."""
    from PIL import Image

    from cadrecon.cad.kernel import build_solid
    from cadrecon.cad.mesh import FINE_TESSELLATION, tessellate
    from cadrecon.cad.sequence import CADSequence
    from cadrecon.render import build_renderer
    from cadrecon.render.pinhole import bounding_sphere, intrinsics_from_fov, look_at

    renderer = renderer or build_renderer("egl")
    views = np.radians(PREVIEW_VIEWS_DEG)
    directions = np.stack([np.cos(views[:, 0]) * np.cos(views[:, 1]), np.sin(views[:, 0]) * np.cos(views[:, 1]),
                           np.sin(views[:, 1])], axis=-1)  # (2, 3)
    mesh = tessellate(build_solid(CADSequence.from_vector(vec).to_geometry()).shape, FINE_TESSELLATION)
    center, radius = bounding_sphere(mesh.vertices)
    eyes = center + directions * radius / np.sin(np.radians(PREVIEW_FOV_DEG) / 2)  # the sphere fills the view
    intrinsics = np.repeat(intrinsics_from_fov(PREVIEW_FOV_DEG, (size, size))[None], len(eyes), axis=0)
    result = renderer.render(mesh, intrinsics, look_at(eyes, center), (size, size))
    Image.fromarray(np.concatenate(list(result.rgb), axis=1)).save(path)
    return result.renderer
