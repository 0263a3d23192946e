"""Frames -> model views in ``cadrecon reconstruct``: a centred view is exactly the camera it
claims (re-rendering the object with the new intrinsics and extrinsics gives the same picture),
backgrounds become white, alpha channels are masks, images and videos read with clear errors."""

from __future__ import annotations

import logging

import imageio_ffmpeg
import numpy as np
import pytest
import trimesh
from PIL import Image

from cadrecon.reconstruct import ReconstructError
from cadrecon.reconstruct.inputs import Frame, evenly_spaced, image_paths, read_image, read_video
from cadrecon.reconstruct.views import TRAINING_BOX_FILL, estimate_background, prepare_view
from cadrecon.render import build_renderer
from cadrecon.render.pinhole import look_at

SIZE = 112


@pytest.fixture(scope="module")
def part() -> trimesh.Trimesh:
    """An L-shaped bracket with a peg: no symmetry that could hide a flipped or rotated view."""
    base = trimesh.creation.box((0.8, 0.5, 0.15))
    wall = trimesh.creation.box((0.15, 0.5, 0.5))
    wall.apply_translation((0.325, 0.0, 0.325))
    peg = trimesh.creation.cylinder(radius=0.08, height=0.3)
    peg.apply_translation((-0.2, 0.1, 0.2))
    return trimesh.util.concatenate([base, wall, peg])


@pytest.fixture(scope="module")
def renderer():
    return build_renderer("egl")


def off_centre_shot(part, renderer, width=200, height=150):
    """A photo-like frame: the part off to one side, an off-centre principal point."""
    K = np.array([[210.0, 0.0, 96.0], [0.0, 210.0, 80.0], [0.0, 0.0, 1.0]])
    E = look_at(np.array([[2.0, -1.6, 1.3]]), np.array([0.3, 0.6, -0.2]))[0]
    result = renderer.render(part, K[None], E[None], (height, width))
    return result.rgb[0], result.mask[0], K, E


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_centred_view_is_the_camera_it_claims(part, renderer):
    rgb, mask, K, E = off_centre_shot(part, renderer)
    ys, xs = np.nonzero(mask)
    assert abs(xs.mean() - 100) > 15, "the test needs the part away from the image centre"
    view = prepare_view(Frame(key="shot.png", name="shot.png", image=rgb), SIZE, K)
    assert view.image.shape == (SIZE, SIZE, 3)
    np.testing.assert_allclose(view.intrinsics[:2, 2], [SIZE / 2, SIZE / 2])
    np.testing.assert_allclose(view.rotation @ view.rotation.T, np.eye(3), atol=1e-12)
    seen = view.image.min(axis=-1) < 200
    expected = renderer.render(part, view.intrinsics[None], view.extrinsics(E)[None], (SIZE, SIZE)).mask[0]
    assert iou(seen, expected) > 0.95
    # to a fraction of a pixel: a half-pixel slip in the warp's conventions would show here
    offset = np.array(np.nonzero(seen)).mean(axis=1) - np.array(np.nonzero(expected)).mean(axis=1)
    assert np.abs(offset).max() < 0.3
    # centred, and filling the view as in training
    ys, xs = np.nonzero(seen)
    middle = (SIZE - 1) / 2
    assert abs((xs.min() + xs.max()) / 2 - middle) <= 2.5 and abs((ys.min() + ys.max()) / 2 - middle) <= 2.5
    long_side = max(np.ptp(xs), np.ptp(ys)) + 1
    assert long_side == pytest.approx(TRAINING_BOX_FILL * SIZE, abs=3)


def test_without_a_camera_the_view_is_a_square_crop(part, renderer):
    rgb, mask, _, _ = off_centre_shot(part, renderer)
    view = prepare_view(Frame(key=0, name="frame 0", image=rgb), SIZE)
    np.testing.assert_array_equal(view.rotation, np.eye(3))
    seen = view.image.min(axis=-1) < 200
    ys, xs = np.nonzero(seen)
    assert max(np.ptp(xs), np.ptp(ys)) + 1 == pytest.approx(TRAINING_BOX_FILL * SIZE, abs=3)
    # a crop keeps shapes: the part's box keeps its aspect ratio
    ys0, xs0 = np.nonzero(mask)
    assert (np.ptp(xs) + 1) / (np.ptp(ys) + 1) == pytest.approx((np.ptp(xs0) + 1) / (np.ptp(ys0) + 1), rel=0.06)


def test_uniform_background_becomes_white(part, renderer):
    rgb, mask, K, _ = off_centre_shot(part, renderer)
    noise = np.random.default_rng(0).integers(-4, 5, rgb.shape)
    backdrop = np.where(mask[..., None], rgb, np.array([40, 120, 200]) + noise).clip(0, 255).astype(np.uint8)
    estimated = estimate_background(backdrop)
    np.testing.assert_allclose(estimated.colour, [40, 120, 200], atol=1.5)
    assert estimated.uniform
    clean = prepare_view(Frame(key="a", name="a", image=rgb), SIZE, K)
    coloured = prepare_view(Frame(key="b", name="b", image=backdrop), SIZE, K)
    assert clean.box == coloured.box
    background = clean.image.min(axis=-1) == 255
    assert (coloured.image[background] >= 250).mean() > 0.99
    assert np.abs(coloured.image.astype(int) - clean.image.astype(int)).mean() < 3


def test_cluttered_border_warns(part, renderer, caplog):
    rgb, mask, K, _ = off_centre_shot(part, renderer)
    clutter = np.random.default_rng(1).integers(0, 256, rgb.shape)
    busy = np.where(mask[..., None], rgb, clutter).astype(np.uint8)
    with caplog.at_level(logging.WARNING, logger="cadrecon.reconstruct"):
        prepare_view(Frame(key="busy.png", name="busy.png", image=busy), SIZE, K)
    assert "busy.png: the image border is not one colour" in caplog.text


def test_alpha_channel_is_the_mask(part, renderer, tmp_path):
    rgb, mask, K, _ = off_centre_shot(part, renderer)
    rgba = np.dstack([np.where(mask[..., None], rgb, [255, 0, 255]), np.where(mask, 255, 0)]).astype(np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "cutout.png")
    frame = read_image(str(tmp_path / "cutout.png"))
    np.testing.assert_array_equal(frame.mask, mask)
    np.testing.assert_array_equal(frame.image, rgb)  # composited on white, like the render
    view = prepare_view(frame, SIZE, K)
    reference = prepare_view(Frame(key="r", name="r", image=rgb), SIZE, K)
    assert view.background is None and view.box == reference.box


def test_an_empty_frame_has_no_view():
    assert prepare_view(Frame(key=0, name="blank", image=np.full((40, 50, 3), 255, np.uint8)), SIZE) is None


def test_exif_orientation_unless_the_camera_records_the_stored_pixels(tmp_path):
    stored = np.zeros((30, 40, 3), np.uint8)
    stored[:, :10] = 255  # a white band on the left of the stored pixels
    picture = Image.fromarray(stored)
    exif = picture.getexif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    picture.save(tmp_path / "phone.jpg", exif=exif, quality=95)
    assert read_image(str(tmp_path / "phone.jpg")).size == (30, 40)
    assert read_image(str(tmp_path / "phone.jpg"), stored_size=(40, 30)).size == (40, 30)


def test_image_inputs_fail_clearly(tmp_path):
    (tmp_path / "notes.png").write_text("not an image")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReconstructError, match=r"notes\.png: not a readable image"):
        read_image(str(tmp_path / "notes.png"))
    with pytest.raises(ReconstructError, match=r"image folder .*empty holds no image file"):
        image_paths([str(tmp_path / "empty")])
    with pytest.raises(ReconstructError, match=r"image .*missing\.png: no such file"):
        image_paths([str(tmp_path / "missing.png")])


def write_video(path, frames, fps=10):
    writer = imageio_ffmpeg.write_frames(str(path), frames[0].shape[1::-1], fps=fps, quality=9, macro_block_size=1)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def test_video_frames_are_spread_evenly_and_checked(tmp_path):
    frames = [np.full((32, 48, 3), 20 * i, np.uint8) for i in range(10)]
    write_video(tmp_path / "clip.mp4", frames)
    read = read_video(str(tmp_path / "clip.mp4"), max_frames=4)
    assert [f.key for f in read] == evenly_spaced(range(10), 4) == [0, 3, 6, 9]
    for f in read:  # the right frames, not just the right count
        assert abs(float(f.image.mean()) - 20 * f.key) < 4
    with_cameras = read_video(str(tmp_path / "clip.mp4"), max_frames=36, frame_numbers=[1, 5, 8])
    assert [f.key for f in with_cameras] == [1, 5, 8]
    with pytest.raises(ReconstructError, match=r"has 10 frames \(0\.\.9\), but cameras are given for frame 12"):
        read_video(str(tmp_path / "clip.mp4"), frame_numbers=[2, 12])
    (tmp_path / "fake.mp4").write_text("no video here")
    with pytest.raises(ReconstructError, match=r"fake\.mp4: not a readable video"):
        read_video(str(tmp_path / "fake.mp4"))
    with pytest.raises(ReconstructError, match=r"nothing\.mp4: no such file"):
        read_video(str(tmp_path / "nothing.mp4"))
