"""Render-and-compare verification (``model.verifier``): a program moved on its codes is the same
solid moved; the cameras' look-at point and the visual hull's box are where the part is; the
verifier keeps the candidate that is the input's part, placed where the input has it; and an
input it cannot judge, or a configuration it cannot work with, is handled as documented."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cadrecon.cad.placement import PlacementOutOfRange, similarity_transformed
from cadrecon.cad.pool import WorkerPool
from cadrecon.cad.synth import generate_program
from cadrecon.models.verification import (
    VERIFIERS,
    SilhouetteVerifier,
    foreground_masks,
    look_at_point,
    silhouette_mesh,
    visual_hull_box,
)
from cadrecon.render import build_renderer
from cadrecon.render.pictures import program_mesh
from cadrecon.render.trajectory import HandheldOrbit

SIZE = 64


def program_with_arc() -> np.ndarray:
    """A synthetic program that has an arc (the row a second quantization would break)."""
    for seed in range(200):
        vec = generate_program(seed).to_vector()
        if (vec[:, 0] == 1).any():
            return vec
    raise AssertionError("no synthetic program with an arc in 200 seeds")


def views_of(vec: np.ndarray, seed: int = 0, views: int = 8, size: int = SIZE):
    """The program's solid seen along a hand-held orbit: (1, S, 3, H, W) float views on white and
    the cameras (1, S, 3, 3) / (1, S, 3, 4) as a batch holds them."""
    mesh = program_mesh(vec)
    trajectory = HandheldOrbit(num_views=views).sample(seed, (size, size), points=mesh.vertices)
    K, E = trajectory.intrinsics(), trajectory.extrinsics()
    rgb = build_renderer("egl").render(mesh, K, E, (size, size)).rgb
    images = torch.from_numpy(rgb).permute(0, 3, 1, 2)[None].float() / 255
    return images, torch.from_numpy(K)[None].float(), torch.from_numpy(E)[None].float(), mesh, trajectory


def test_a_program_moved_on_its_codes_is_its_solid_moved() -> None:
    vec = program_with_arc()
    assert np.array_equal(similarity_transformed(vec, np.zeros(3), 1.0), vec)  # arcs survive unchanged
    before = program_mesh(vec)
    moved = program_mesh(similarity_transformed(vec, np.array([0.1, -0.05, 0.02]), 0.6))
    expected = 0.6 * (before.bounds + np.array([0.1, -0.05, 0.02]))
    assert np.abs(moved.bounds - expected).max() < 2.5 / 128  # within a code or two of each placed value
    assert moved.volume == pytest.approx(0.6 ** 3 * before.volume, rel=0.06)


def test_a_placement_that_leaves_the_code_range_is_refused_not_clipped() -> None:
    with pytest.raises(PlacementOutOfRange, match="code range"):
        similarity_transformed(program_with_arc(), np.zeros(3), 3.0)
    with pytest.raises(ValueError, match="positive finite scale"):
        similarity_transformed(program_with_arc(), np.zeros(3), 0.0)


def test_the_look_at_point_and_the_hull_box_are_where_the_part_is() -> None:
    vec = program_with_arc()
    images, K, E, mesh, trajectory = views_of(vec)
    assert np.allclose(look_at_point(E[0].double().numpy()), trajectory.center, atol=1e-4)
    box = visual_hull_box(foreground_masks(images[0]), K[0].double().numpy(), E[0].double().numpy(), 48)
    assert box is not None
    centre, extents = box
    true_centre, true_extents = mesh.bounds.mean(0), mesh.extents
    voxel = 2.0 * trajectory.radius / 48 * 2
    assert np.all(extents >= true_extents - voxel)  # a hull holds the part
    assert np.abs(centre - true_centre).max() < 0.1 * true_extents.max()
    assert np.abs(extents - true_extents).max() < 0.25 * true_extents.max()


def test_the_verifier_keeps_the_input_part_and_places_it_where_the_input_has_it() -> None:
    target = program_with_arc()
    images, K, E, mesh, _ = views_of(target)
    # the right solid at the wrong place and size, and another part at the right place
    displaced = similarity_transformed(target, np.array([0.2, 0.1, -0.1]), 0.5)
    other = next(v for v in (generate_program(s).to_vector() for s in range(300, 400))
                 if abs(program_mesh(v).volume - mesh.volume) > 0.3 * mesh.volume)
    verifier = SilhouetteVerifier(retrieved=0, hull_resolution=48)
    mask = torch.ones(1, images.shape[1], dtype=torch.bool)
    with WorkerPool(workers=1) as pool:
        verdict, = verifier.select([[other, displaced]], [[None, None]], [[0.0, 0.0]], images, mask, mask, K, E, pool)
    assert verdict.chosen == 1 and verdict.placed
    assert verdict.scores[1] > verdict.scores[0] and verdict.scores[1] > 0.8
    placed = program_mesh(verdict.program)
    assert np.abs(placed.bounds - mesh.bounds).max() < 0.1 * mesh.extents.max()


@pytest.mark.parametrize("seed", [1, 2])
def test_placing_hull_on_hull_removes_the_hulls_excess_over_the_parts_box(seed: int) -> None:
    # scenes where the input's hull box is 5-11% larger than the part's: the first placement
    # inherits that, the refined one (the candidate's own hull onto the input's) does not
    target = generate_program(seed + 10).to_vector()
    images, K, E, mesh, _ = views_of(target, seed=seed)
    displaced = similarity_transformed(target, np.array([0.2, 0.1, -0.1]), 0.5)
    mask = torch.ones(1, images.shape[1], dtype=torch.bool)
    error = {}
    with WorkerPool(workers=1) as pool:
        for refine in (False, True):
            verifier = SilhouetteVerifier(retrieved=0, refine_placement=refine)
            verdict, = verifier.select([[displaced]], [[None]], [[0.0]], images, mask, mask, K, E, pool)
            placed = program_mesh(verdict.program)
            error[refine] = float(np.abs(placed.extents / mesh.extents - 1).max())
    assert error[False] > 0.05 and error[True] < 0.03, error


def test_an_input_without_cameras_a_background_or_a_buildable_candidate_keeps_the_decoders_first_program() -> None:
    target = program_with_arc()
    images, K, E, _, _ = views_of(target)
    views = images.shape[1]
    real, no_camera = torch.ones(1, views, dtype=torch.bool), torch.zeros(1, views, dtype=torch.bool)
    broken = target.copy()
    broken[:, 0] = 3  # every row EOS: nothing to build
    verifier = SilhouetteVerifier(retrieved=0, hull_resolution=32)
    grey = torch.full_like(images, 0.5)  # a background the masks cannot tell from the part
    with WorkerPool(workers=1) as pool:
        unposed, = verifier.select([[target]], [[None]], [[0.0]], images, real, no_camera, K, E, pool)
        unbuilt, = verifier.select([[broken]], [[None]], [[0.0]], images, real, real, K, E, pool)
        unmasked, = verifier.select([[target]], [[None]], [[0.0]], grey, real, real, K, E, pool)
    for verdict, first in ((unposed, target), (unbuilt, broken), (unmasked, target)):
        assert verdict.chosen == -1 and not verdict.placed and np.array_equal(verdict.program, first)
    assert unbuilt.scores == (-1.0,)


def test_memory_meshes_are_built_once_per_memory() -> None:
    target = program_with_arc()
    images, K, E, _, _ = views_of(target, views=4)
    mask = torch.ones(1, 4, dtype=torch.bool)
    verifier = SilhouetteVerifier(retrieved=1, hull_resolution=32)
    with WorkerPool(workers=1) as pool:
        verifier.select([[target, target]], [[None, 7]], [[0.0, 0.0]], images, mask, mask, K, E, pool)
        assert set(verifier._memory_meshes) == {7}
        verifier.forget()
        assert not verifier._memory_meshes
    vertices, faces = silhouette_mesh(target)
    assert vertices.dtype == np.float32 and faces.shape[1] == 3


@pytest.mark.parametrize("name", VERIFIERS.names())
def test_every_registered_verifier_builds_with_its_defaults(name: str) -> None:
    assert hasattr(VERIFIERS.build(name), "select")


def test_a_verifier_that_retrieves_without_a_program_memory_is_refused_naming_both() -> None:
    from tests.test_camera_reach import tiny_module

    with pytest.raises(ValueError, match="verifier_kwargs.retrieved=8.*program_memory is false"):
        tiny_module(verifier="silhouette", verifier_kwargs={"retrieved": 8})
    assert tiny_module(verifier="silhouette", verifier_kwargs={"retrieved": 0}).verifier is not None
    with pytest.raises(ValueError, match="verifier_kwargs.same_commands=4.*program_memory is false"):
        tiny_module(verifier="silhouette", verifier_kwargs={"retrieved": 0, "same_commands": 4})
    with pytest.raises(ValueError, match="min_views"):
        SilhouetteVerifier(min_views=1)
    with pytest.raises(ValueError, match="max_foreground"):
        SilhouetteVerifier(max_foreground=0.0)


def test_the_decoders_likelihood_chooses_between_candidates_the_silhouettes_rate_alike() -> None:
    target = program_with_arc()
    images, K, E, mesh, _ = views_of(target)
    other = next(v for v in (generate_program(s).to_vector() for s in range(300, 400))
                 if abs(program_mesh(v).volume - mesh.volume) > 0.3 * mesh.volume)
    mask = torch.ones(1, images.shape[1], dtype=torch.bool)
    chosen = {}
    with WorkerPool(workers=1) as pool:
        for margin in (0.0, 1.0):  # the decoder proposes `other` and finds it likelier; the memory has the target
            verifier = SilhouetteVerifier(retrieved=1, hull_resolution=32, margin=margin)
            verdict, = verifier.select([[other, target]], [[None, 5]], [[0.0, -100.0]], images, mask, mask, K, E,
                                       pool)
            chosen[margin] = verdict.chosen
            assert verdict.scores[1] > verdict.scores[0]
    assert chosen == {0.0: 1, 1.0: 0}


def test_with_same_commands_a_memory_program_of_the_decoders_sequence_is_kept_first_within_the_margin() -> None:
    target = program_with_arc()
    images, K, E, mesh, _ = views_of(target)
    # a memory program of another command sequence, the decoder finds likeliest; and one of the
    # decoder's sequence (the target itself), which the decoder finds least likely
    other = next(v for v in (generate_program(s).to_vector() for s in range(300, 400))
                 if len(v) != len(target) or (v[:, 0] != target[:, 0]).any())
    mask = torch.ones(1, images.shape[1], dtype=torch.bool)
    chosen = {}
    with WorkerPool(workers=1) as pool:
        for same_commands in (0, 1):
            verifier = SilhouetteVerifier(retrieved=1, same_commands=same_commands, hull_resolution=32, margin=1.0)
            verdict, = verifier.select([[target, other, target]], [[None, 4, 5]], [[-50.0, 0.0, -100.0]], images,
                                       mask, mask, K, E, pool)
            chosen[same_commands] = verdict.chosen
    # without it the likelihood decides (the other program); with it the memory's program of the
    # decoder's sequence, not the decoder's own draft of it
    assert chosen == {0: 1, 1: 2}
    with pytest.raises(ValueError, match="same_commands must be >= 0"):
        SilhouetteVerifier(same_commands=-1)


def test_a_model_whose_verifier_cannot_judge_an_input_reports_the_beams_choice() -> None:
    from tests.test_camera_reach import tiny_module

    module = tiny_module(verifier="silhouette", verifier_kwargs={"retrieved": 0}, beam_size=2).eval()
    images, K, E, _, _ = views_of(program_with_arc(), views=3, size=56)
    views = images.shape[1]
    batch = {"images": images, "view_mask": torch.ones(1, views, dtype=torch.bool),
             "has_camera": torch.zeros(1, views, dtype=torch.bool), "intrinsics": K, "extrinsics": E,
             "id": ["part/0"]}
    with torch.no_grad():
        out = module(batch)
    try:
        for choose_buildable in (False, True):
            programs, verdicts = module.final_programs(batch, out, choose_buildable=choose_buildable)
            assert verdicts[0].chosen == -1
            assert np.array_equal(programs[0], module.decode(out, choose_buildable=choose_buildable)[0])
    finally:
        module.close_kernel_pool()
