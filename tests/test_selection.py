"""View-selection policies: determinism, spread on a 36-frame orbit, normalized terms, YAML config."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import yaml

from cadrecon.render.pinhole import intrinsics_from_fov, look_at
from cadrecon.render.trajectory import HandheldOrbit
from cadrecon.selection import (
    SELECTION,
    GeometryAwareSelection,
    RandomSelection,
    UniformSelection,
    ViewCandidates,
    build_policy,
    select_views,
)
from cadrecon.selection.gad import CameraLayout, quality_terms

SIZE = 48


def object_images(num_views: int, blur_peak: int | None = None) -> np.ndarray:
    """White frames with a dark box whose width follows the orbit; optionally blurred everywhere
    but near ``blur_peak``, so that sharpness has one smooth maximum."""
    images = np.full((num_views, SIZE, SIZE, 3), 255, dtype=np.uint8)
    for v in range(num_views):
        half = 6 + int(round(5 * abs(np.cos(2 * np.pi * v / num_views))))
        images[v, 14:34, 24 - half:24 + half] = 40 + (v * 5) % 120
        images[v, 18:22, 24 - half:24 + half] = 230  # an edge pattern for the Laplacian
    if blur_peak is not None:
        for v in range(num_views):
            passes = min(abs(v - blur_peak), num_views - abs(v - blur_peak))
            frame = images[v].astype(np.float64)
            for _ in range(passes):  # box blur, stronger away from the peak
                frame = (frame + np.roll(frame, 1, 0) + np.roll(frame, -1, 0)
                         + np.roll(frame, 1, 1) + np.roll(frame, -1, 1)) / 5
            images[v] = np.clip(frame, 0, 255).astype(np.uint8)
    return images


def circular_orbit(num_views: int = 36) -> ViewCandidates:
    """Cameras on a circle around the origin, elevation varying smoothly, looking at the origin."""
    azimuth = np.radians(23.0 + 360.0 * np.arange(num_views) / num_views)
    elevation = np.radians(20.0 + 15.0 * np.sin(2 * np.pi * np.arange(num_views) / num_views))
    eyes = 2.5 * np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                           np.sin(elevation)], axis=1)
    intrinsics = np.repeat(intrinsics_from_fov(45.0, (SIZE, SIZE))[None], num_views, axis=0)
    return ViewCandidates(object_images(num_views), intrinsics, look_at(eyes, np.zeros(3)), key="orbit")


def handheld_orbit(seed: int, blur_peak: int | None = None) -> ViewCandidates:
    trajectory = HandheldOrbit().sample(seed, (SIZE, SIZE), center=(0.1, -0.05, 0.0), radius=0.75)
    return ViewCandidates(object_images(trajectory.num_views, blur_peak), trajectory.intrinsics(),
                          trajectory.extrinsics(), key=f"seed{seed}")


def has_neighbours(picks: list[int], num_views: int) -> bool:
    """Two picks one frame apart, counting the wrap of a closed orbit (frame V-1 next to 0)."""
    chosen = set(picks)
    return any((i + 1) % num_views in chosen for i in chosen)


# --- GAD ---------------------------------------------------------------------------------------


def test_gad_is_deterministic() -> None:
    frames = handheld_orbit(3)
    first = GeometryAwareSelection().greedy_order(frames, 8)
    copy = ViewCandidates(frames.images.copy(), frames.intrinsics.copy(), frames.extrinsics.copy())
    assert GeometryAwareSelection().greedy_order(copy, 8) == first
    assert GeometryAwareSelection().select(frames, 8) == sorted(first)
    assert len(set(first)) == 8


@pytest.mark.parametrize("frames", [circular_orbit(), *(handheld_orbit(seed) for seed in range(4))],
                         ids=["circle", *(f"handheld{seed}" for seed in range(4))])
def test_gad_spreads_eight_views_over_a_36_frame_orbit(frames: ViewCandidates) -> None:
    picks = GeometryAwareSelection().select(frames, 8)
    assert len(picks) == 8 and not has_neighbours(picks, 36), picks
    # the picks cover the orbit: no azimuth gap wider than a third of a turn
    azimuths = np.sort(np.degrees(CameraLayout.from_extrinsics(frames.extrinsics).azimuths[picks]) % 360)
    gaps = np.diff(np.concatenate([azimuths, azimuths[:1] + 360]))
    assert gaps.max() < 120, gaps


def test_redundancy_term_keeps_near_duplicates_out() -> None:
    # Sharpness peaks smoothly at frame 10: quality alone takes a run of neighbouring frames ...
    frames = handheld_orbit(1, blur_peak=10)
    quality_only = GeometryAwareSelection(lambda_c=0.0, lambda_q=1.0, lambda_r=0.0).select(frames, 8)
    assert has_neighbours(quality_only, 36)
    # ... while quality with the redundancy penalty (no coverage term) and the default do not.
    for policy in (GeometryAwareSelection(lambda_c=0.0, lambda_q=0.6, lambda_r=0.4), GeometryAwareSelection()):
        picks = policy.select(frames, 8)
        assert not has_neighbours(picks, 36), picks


def test_gad_first_pick_is_the_best_quality_frame() -> None:
    frames = handheld_orbit(2, blur_peak=17)
    policy = GeometryAwareSelection()
    quality = policy.terms(frames, [])["Q"]
    assert policy.greedy_order(frames, 3)[0] == int(np.argmax(quality)) == 17


def test_every_term_is_normalized() -> None:
    frames = handheld_orbit(5, blur_peak=4)
    policy = GeometryAwareSelection(coverage_weights=(2, 1, 1), quality_weights=(1, 0, 3))
    rng = np.random.default_rng(0)
    for size in (0, 1, 3, 8, 35):
        selected = sorted(rng.choice(36, size=size, replace=False).tolist())
        terms = policy.terms(frames, selected)
        for name in ("C", "Q", "R", *(f"{g}_{t}" for g, t in itertools.product("CR", ("axis", "center", "azimuth"))),
                     "Q_sharpness", "Q_entropy", "Q_foreground"):
            assert terms[name].shape == (36,)
            assert terms[name].min() >= 0.0 and terms[name].max() <= 1.0, (name, size)
        if selected:
            # a selected frame covers nothing new and is fully redundant with itself
            assert np.allclose(terms["C"][selected], 0.0) and np.allclose(terms["R"][selected], 1.0)


def test_quality_terms_measure_what_they_say() -> None:
    images = np.full((3, SIZE, SIZE, 3), 255, dtype=np.uint8)
    images[0, ::2] = 0  # stripes: sharp, half foreground
    images[1, : SIZE // 4] = 128  # flat band: no edges inside, a quarter foreground
    masks = np.zeros((3, SIZE, SIZE), dtype=bool)
    masks[2, :, :10] = True
    terms = quality_terms(ViewCandidates(images))
    assert np.argmax(terms["sharpness"]) == 0 and terms["sharpness"].min() == 0.0
    assert terms["foreground"][0] == pytest.approx(0.5) and terms["foreground"][1] == pytest.approx(0.25)
    assert terms["foreground"][2] == 0.0 and terms["entropy"][2] == 0.0  # all white: nothing
    assert quality_terms(ViewCandidates(images, masks=masks))["foreground"][2] == pytest.approx(10 / SIZE)
    float_terms = quality_terms(ViewCandidates(images.astype(np.float32) / 255))
    np.testing.assert_allclose(float_terms["entropy"], terms["entropy"])


def test_camera_layout_recovers_the_orbit() -> None:
    frames = circular_orbit()
    layout = CameraLayout.from_extrinsics(frames.extrinsics)
    assert np.allclose(layout.target, 0.0, atol=1e-9)
    assert abs(layout.up @ np.array([0.0, 0.0, 1.0])) > 0.98
    steps = np.degrees(np.angle(np.exp(1j * np.diff(layout.azimuths))))
    np.testing.assert_allclose(np.abs(steps), 10.0, atol=1.0)


def test_video_without_cameras_falls_back_to_quality_and_time() -> None:
    images = object_images(60, blur_peak=30)
    picks = GeometryAwareSelection().greedy_order(ViewCandidates(images), 6)
    assert picks[0] == 30  # the sharpest frame first
    assert not any(abs(a - b) <= 1 for a, b in itertools.combinations(picks, 2))
    assert {"C_temporal", "R_temporal"} <= set(GeometryAwareSelection().terms(ViewCandidates(images), picks))
    assert GeometryAwareSelection().select(ViewCandidates(images[:1]), 8) == [0]  # any V, k > V


def test_gad_lambdas_come_from_yaml() -> None:
    config = yaml.safe_load("""
    selection:
      name: gad
      lambda_c: 0.0
      lambda_q: 0.6
      lambda_r: 0.4
      quality_weights: [1.0, 0.0, 0.0]
      redundancy_radius: 0.3
    """)
    policy = build_policy(config["selection"])
    assert isinstance(policy, GeometryAwareSelection)
    assert (policy.lambda_c, policy.lambda_q, policy.lambda_r) == (0.0, 0.6, 0.4)
    np.testing.assert_allclose(policy.quality_weights, [1.0, 0.0, 0.0])
    frames = handheld_orbit(1, blur_peak=10)
    assert policy.select(frames, 8) != build_policy("gad").select(frames, 8)
    with pytest.raises(ValueError, match="name"):
        build_policy({"lambda_c": 1.0})
    with pytest.raises(KeyError, match="known"):
        build_policy("best")
    with pytest.raises(ValueError, match="coverage_weights"):
        GeometryAwareSelection(coverage_weights=(0, 0, 0))


# --- random, uniform, the shared interface -------------------------------------------------------


@pytest.mark.parametrize("num_views,k", [(36, 8), (37, 8), (100, 7), (8, 8), (5, 2), (36, 1)])
def test_uniform_spreads_evenly(num_views: int, k: int) -> None:
    frames = ViewCandidates(np.zeros((num_views, 4, 4, 3), dtype=np.uint8))
    picks = UniformSelection().select(frames, k)
    assert picks == sorted(set(picks)) and len(picks) == k and 0 <= picks[0] and picks[-1] < num_views
    gaps = np.diff(picks + [picks[0] + num_views])  # the wrap of a closed orbit included
    assert gaps.max() - gaps.min() <= 1


def test_uniform_on_36_frames() -> None:
    frames = ViewCandidates(np.zeros((36, 4, 4, 3), dtype=np.uint8))
    assert UniformSelection().select(frames, 8) == [2, 6, 11, 15, 20, 24, 29, 33]


def test_random_is_seeded_per_sample() -> None:
    images = np.zeros((36, 4, 4, 3), dtype=np.uint8)
    a, b = ViewCandidates(images, key="0000/00000007"), ViewCandidates(images, key="0000/00000061")
    picks = RandomSelection(seed=3).select(a, 8)
    assert picks == RandomSelection(seed=3).select(a, 8) == sorted(set(picks)) and len(picks) == 8
    assert RandomSelection(seed=3).select(b, 8) != picks
    assert RandomSelection(seed=4).select(a, 8) != picks
    assert RandomSelection().select(a, 50) == list(range(36))


@pytest.mark.parametrize("name", SELECTION.names())
def test_every_policy_picks_k_sorted_distinct_frames_reproducibly(name: str) -> None:
    frames = handheld_orbit(1)
    policy = SELECTION.build(name)  # every policy builds with its defaults
    for k in (1, 5, frames.num_views - 1):
        picks = policy.select(frames, k)
        assert picks == sorted(set(picks)) and len(picks) == k, (k, picks)
        assert all(isinstance(i, int) and 0 <= i < frames.num_views for i in picks)
        assert SELECTION.build(name).select(frames, k) == picks  # the same sample, the same picks
    assert policy.select(frames, frames.num_views + 3) == list(range(frames.num_views))
    with pytest.raises(ValueError, match="budget"):
        policy.select(frames, 0)


def test_registry_and_one_call_form() -> None:
    assert {"gad", "random", "uniform"} <= set(SELECTION.names())
    frames = handheld_orbit(0)
    picks = select_views("gad", frames.images, frames.intrinsics, frames.extrinsics, 8, sample_id="x",
                         lambda_r=0.3)
    assert picks == GeometryAwareSelection(lambda_r=0.3).select(frames, 8)


def test_bad_candidates_and_budgets_raise() -> None:
    images = np.zeros((4, 8, 8, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="images"):
        ViewCandidates(images[..., 0])
    with pytest.raises(ValueError, match="extrinsics"):
        ViewCandidates(images, extrinsics=np.zeros((3, 3, 4)))
    with pytest.raises(ValueError, match="masks"):
        ViewCandidates(images, masks=np.zeros((4, 8, 9), dtype=bool))
    with pytest.raises(ValueError, match="budget"):
        UniformSelection().select(ViewCandidates(images), 0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        quality_terms(ViewCandidates(images.astype(np.float32) + 2.0))
