"""Renderers (cadrecon.render.renderers): exact camera convention, egl == raycast, fallback, fork."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.ndimage import binary_dilation

from cadrecon.render import RENDERERS, RendererUnavailable, build_renderer
from cadrecon.render.renderers import EglRenderer, RenderResult
from cadrecon.render.trajectory import HandheldOrbit


def cad_like_mesh() -> trimesh.Trimesh:
    """A ring beside a block: concave, two parts, flat and curved faces, off-centre like DeepCAD parts."""
    ring = trimesh.creation.annulus(r_min=0.2, r_max=0.45, height=0.3, sections=40)
    block = trimesh.creation.box(extents=(0.3, 0.6, 0.2))
    block.apply_translation((0.65, 0.1, -0.05))
    return trimesh.util.concatenate([ring, block])


MESH = cad_like_mesh()


def cameras(size: tuple[int, int], views: int, shift_principal_point: bool = False) -> tuple[np.ndarray, np.ndarray]:
    trajectory = HandheldOrbit(num_views=views).sample(5, size, points=MESH.vertices)
    intrinsics = trajectory.intrinsics()
    if shift_principal_point:
        # An off-centre principal point (by fractions of a pixel too) exposes a wrong pixel convention.
        intrinsics[:, 0, 2] += 5.3
        intrinsics[:, 1, 2] -= 3.6
    return intrinsics, trajectory.extrinsics()


CASES = {
    "square-224": ((224, 224), 3, False),
    "square-518": ((518, 518), 1, False),
    "wide-off-centre": ((72, 120), 6, True),
    "tall": ((120, 72), 4, False),
}


# Constructor arguments that keep a renderer from standing in for another (EGL falls back to the
# ray caster where it has no device: here that must fail, not pass as EGL).
STRICT = {"egl": {"fallback_to_raycast": False}}


@pytest.fixture(scope="module")
def renders() -> dict[tuple[str, str], tuple[RenderResult, np.ndarray, np.ndarray]]:
    """Every case rendered by every registered renderer (one EGL context for the module)."""
    renderers = {name: build_renderer(name, **STRICT.get(name, {})) for name in RENDERERS.names()}
    results = {}
    for case, (size, views, shifted) in CASES.items():
        intrinsics, extrinsics = cameras(size, views, shifted)
        for name, renderer in renderers.items():
            results[name, case] = (renderer.render(MESH, intrinsics, extrinsics, size), intrinsics, extrinsics)
    return results


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("name", RENDERERS.names())
def test_projected_surface_points_land_in_the_mask(renders, name: str, case: str) -> None:
    result, intrinsics, extrinsics = renders[name, case]
    assert result.renderer == name
    points, _ = trimesh.sample.sample_surface(MESH, 3000, seed=0)
    views, height, width = result.mask.shape
    for view in range(views):
        camera = points @ extrinsics[view, :, :3].T + extrinsics[view, :, 3]
        pixels = camera @ intrinsics[view].T
        # Integer pixel coordinates are pixel centres: the pixel of (u, v) is (round(u), round(v)).
        u = np.rint(pixels[:, 0] / pixels[:, 2]).astype(int)
        v = np.rint(pixels[:, 1] / pixels[:, 2]).astype(int)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        assert inside.mean() > 0.9
        dilated = binary_dilation(result.mask[view], structure=np.ones((3, 3), dtype=bool))
        assert dilated[v[inside], u[inside]].mean() >= 0.995


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("name", RENDERERS.names())
def test_depth_back_projects_onto_the_surface(renders, name: str, case: str) -> None:
    result, intrinsics, extrinsics = renders[name, case]
    view = 0
    v, u = np.nonzero(result.mask[view])
    pick = np.random.default_rng(0).choice(len(u), size=min(400, len(u)), replace=False)
    z = result.depth[view, v[pick], u[pick]].astype(np.float64)
    rays = np.linalg.solve(intrinsics[view], np.stack([u[pick], v[pick], np.ones_like(z)]))  # (3, P), z = 1
    camera_points = (rays * z).T
    world = (camera_points - extrinsics[view, :, 3]) @ extrinsics[view, :, :3]
    _, distance, _ = trimesh.proximity.closest_point(MESH, world)
    assert np.median(distance) < 1e-6 and distance.max() < 1e-4


@pytest.mark.parametrize("case", CASES)
def test_egl_agrees_with_the_raycast_reference(renders, case: str) -> None:
    egl, raycast = renders["egl", case][0], renders["raycast", case][0]
    assert egl.rgb.shape == raycast.rgb.shape and egl.rgb.dtype == np.uint8
    assert egl.depth.dtype == np.float32 and egl.mask.dtype == bool
    iou = (egl.mask & raycast.mask).sum() / (egl.mask | raycast.mask).sum()
    assert iou >= 0.999
    both = egl.mask & raycast.mask
    depth_error = np.abs(egl.depth[both] - raycast.depth[both]) / raycast.depth[both]
    assert np.median(depth_error) < 1e-6 and np.quantile(depth_error, 0.999) < 1e-3
    # Same shading: colours agree except where two faces meet inside a pixel.
    color_error = np.abs(egl.rgb.astype(int) - raycast.rgb.astype(int))[both].max(axis=-1)
    assert np.mean(color_error <= 1) > 0.99


@pytest.mark.parametrize("name", RENDERERS.names())
def test_white_background_zero_background_depth_shaded_object(renders, name: str) -> None:
    result = renders[name, "wide-off-centre"][0]
    background = ~result.mask
    assert background.any() and result.mask.any()
    assert (result.rgb[background] == 255).all() and (result.depth[background] == 0).all()
    assert (result.depth[result.mask] > 0).all()
    object_colors = result.rgb[result.mask]
    assert object_colors.max() < 255 and np.ptp(object_colors[:, 0]) > 40  # lit and shaded, not flat


def test_registry_knows_the_documented_renderers() -> None:
    assert {"egl", "raycast"} <= set(RENDERERS.names())
    with pytest.raises(KeyError, match=f"known: {', '.join(RENDERERS.names())}"):
        build_renderer("vulkan")


@pytest.mark.parametrize("name", RENDERERS.names())
def test_bad_input_is_refused_naming_it(name: str) -> None:
    renderer = build_renderer(name, **STRICT.get(name, {}))
    intrinsics, extrinsics = cameras((32, 32), 2)
    with pytest.raises(ValueError, match=r"\(V, 3, 4\)"):
        renderer.render(MESH, intrinsics, extrinsics[:, :3, :3], (32, 32))
    with pytest.raises(ValueError, match="2 intrinsics for 1 extrinsics"):
        renderer.render(MESH, intrinsics, extrinsics[:1], (32, 32))
    with pytest.raises(ValueError, match="size"):
        renderer.render(MESH, intrinsics, extrinsics, (0, 32))
    with pytest.raises(ValueError, match="without faces"):
        renderer.render(trimesh.Trimesh(), intrinsics, extrinsics, (32, 32))


def test_egl_without_a_device_falls_back_to_raycast_with_a_warning() -> None:
    intrinsics, extrinsics = cameras((32, 40), 2)
    with pytest.warns(RuntimeWarning, match="no EGL context on device 99.*raycast"):
        result = EglRenderer(device_index=99).render(MESH, intrinsics, extrinsics, (32, 40))
    assert result.renderer == "raycast" and result.mask.any()
    with pytest.raises(RendererUnavailable, match="device 99"):
        EglRenderer(device_index=99, fallback_to_raycast=False).render(MESH, intrinsics, extrinsics, (32, 40))


@pytest.mark.slow
def test_egl_renders_in_forked_workers_and_refuses_a_forked_context() -> None:
    # Run in a fresh interpreter: this test process has already started EGL.
    script = textwrap.dedent(
        """
        import multiprocessing, pickle
        import numpy as np
        from test_render_renderers import MESH, cameras
        from cadrecon.render import build_renderer

        intrinsics, extrinsics = cameras((40, 48), 3)
        renderer = build_renderer("egl")

        def render(_):
            result = renderer.render(MESH, intrinsics, extrinsics, (40, 48))
            return result.renderer, result.mask

        fork = multiprocessing.get_context("fork")
        with fork.Pool(2) as pool:
            in_workers = pool.map(render, range(2))
        in_parent = render(0)
        with fork.Pool(1) as pool:
            after_parent = pool.map(render, range(1))
        copy = pickle.loads(pickle.dumps(renderer))
        copied = copy.render(MESH, intrinsics, extrinsics, (40, 48)).renderer
        print([name for name, _ in in_workers], in_parent[0], after_parent[0][0], copied)
        print(all((mask == in_parent[1]).all() for _, mask in in_workers))
        """
    )
    completed = subprocess.run(
        [sys.executable, "-c", script], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=120
    )
    assert completed.returncode == 0, completed.stderr
    lines = completed.stdout.splitlines()
    # Workers forked before the parent started EGL render with EGL; workers forked after fall back.
    assert lines[0] == "['egl', 'egl'] egl raycast egl"
    assert lines[1] == "True"
    assert "does not survive fork" in completed.stderr
