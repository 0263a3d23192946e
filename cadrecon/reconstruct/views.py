"""Frames -> views as the backbone was trained to see them: white background, object centred.

The benchmark renders (docs/formats.md §5) show the part on pure white, the camera looking at its
centre, the principal point at the image centre, the object's image box filling about 3/4 of the
image side. A user's frame is brought to that form in three steps:

1. **background**: an alpha channel is the object's mask (the image is already on white);
   otherwise the background colour is the median of the image border, its spread the 95th
   percentile of the border pixels' RGB distance to it, and every pixel is blended towards white
   by how close it is to that colour (a soft band, so no jagged outline). A border that is not
   one colour gets a warning: the object then does not separate from its surroundings.
2. **object box**: the bounding box of the foreground after a 3x3 opening, counting only
   connected parts of at least 5 % of the largest (specks of noise do not widen it).
3. **centring**: with a known camera the frame is re-projected into a *virtual camera* at the
   same centre, rotated so that its optical axis passes through the box centre (a homography
   K' Q K^-1), with a square image of the model's size, the principal point at its centre and
   the focal length chosen so the box's longer side fills :data:`TRAINING_BOX_FILL` of it. The
   view's extrinsics become [Q R | Q t] and its intrinsics K': exactly the camera the new image
   was taken with. Without a camera this is a plain square crop around the box, resized (Q = I,
   the principal point moves with the crop).

Pixel convention: OpenCV's, integer coordinates at pixel centres (:mod:`cadrecon.render.pinhole`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cadrecon.reconstruct.inputs import Frame

log = logging.getLogger(__name__)

# Median over the 21 DeepCAD fixture models x 12 trajectory views (p10 0.59, p90 0.83) of the
# object's image box's longer side / the image side (benchmarks/results/reconstruct.md).
TRAINING_BOX_FILL = 0.75
BORDER_FRACTION = 0.02  # border ring width, of the shorter image side (at least 2 px)
MIN_BACKGROUND_TOLERANCE = 12.0  # RGB distance (of 441) that always counts as background
NON_UNIFORM_SPREAD = 40.0  # border spread above which the background is not one colour
MIN_PART_FRACTION = 0.05  # foreground parts smaller than this share of the largest are noise
WHITE = (255, 255, 255)


@dataclass(frozen=True)
class Background:
    colour: np.ndarray  # (3,) RGB, 0..255
    spread: float  # 95th percentile of the border pixels' RGB distance to ``colour``

    @property
    def uniform(self) -> bool:
        return self.spread <= NON_UNIFORM_SPREAD


@dataclass(frozen=True)
class PreparedView:
    """A frame as the model sees it, and the camera that took it."""

    image: np.ndarray  # (S, S, 3) uint8, background white
    intrinsics: np.ndarray  # (3, 3) pixels of ``image``
    rotation: np.ndarray  # (3, 3) Q: virtual camera from source camera (identity without a camera)
    box: tuple[int, int, int, int]  # object box in the source frame: x0, y0, x1, y1 (exclusive)
    background: Background | None  # None where an alpha channel gave the mask

    def extrinsics(self, source_extrinsics: np.ndarray) -> np.ndarray:
        """The source camera's (3, 4) camera-from-world -> the view's: [Q R | Q t]."""
        return self.rotation @ np.asarray(source_extrinsics, dtype=np.float64)


def estimate_background(image: np.ndarray) -> Background:
    """The colour of the border of an (H, W, 3) image and how uniform it is."""
    height, width = image.shape[:2]
    ring = max(2, int(round(BORDER_FRACTION * min(height, width))))
    pixels = np.concatenate([image[:ring].reshape(-1, 3), image[-ring:].reshape(-1, 3),
                             image[:, :ring].reshape(-1, 3), image[:, -ring:].reshape(-1, 3)]).astype(np.float32)
    colour = np.median(pixels, axis=0)
    spread = float(np.percentile(np.linalg.norm(pixels - colour, axis=1), 95))
    return Background(colour=colour, spread=spread)


def foreground_alpha(image: np.ndarray, background: Background) -> np.ndarray:
    """(H, W) float32 in [0, 1]: 0 within the tolerance of the background colour, 1 beyond twice it."""
    tolerance = max(MIN_BACKGROUND_TOLERANCE, 2.0 * background.spread)
    distance = np.linalg.norm(image.astype(np.float32) - background.colour.astype(np.float32), axis=-1)
    return np.clip((distance - tolerance) / tolerance, 0.0, 1.0)


def on_white(image: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Blend (H, W, 3) uint8 towards white where ``alpha`` (H, W) is below 1."""
    a = alpha[..., None]
    return np.clip(image.astype(np.float32) * a + 255.0 * (1.0 - a) + 0.5, 0, 255).astype(np.uint8)


def object_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1), x1/y1 exclusive, of the foreground of an (H, W) bool mask; None if empty."""
    from scipy import ndimage

    if not mask.any():
        return None
    cleaned = ndimage.binary_opening(mask, structure=np.ones((3, 3), dtype=bool))
    if not cleaned.any():  # an object thinner than 3 px: the opening would erase it
        cleaned = mask
    labels, count = ndimage.label(cleaned)
    sizes = np.bincount(labels.ravel())[1:]  # (count,)
    keep = np.isin(labels, 1 + np.flatnonzero(sizes >= MIN_PART_FRACTION * sizes.max()))
    ys, xs = np.nonzero(keep)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def nominal_intrinsics(width: int, height: int) -> np.ndarray:
    """A stand-in camera for a frame without one: focal = the longer side, centred principal point.

    With the identity rotation its value does not change the crop; it only gives the prepared
    view an intrinsics matrix consistent with that crop.
    """
    focal = float(max(width, height))
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def rotation_to_optical_axis(direction: np.ndarray) -> np.ndarray:
    """The smallest rotation Q (3, 3) with Q d/|d| = +z (Rodrigues)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    sine, cosine = np.linalg.norm(axis), float(d[2])
    if sine < 1e-12:
        return np.eye(3)
    k = axis / sine
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + sine * cross + (1.0 - cosine) * cross @ cross


def _resized(image: np.ndarray, intrinsics: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Downscale with antialiasing; intrinsics follow with pixel centres kept (as ``resize_views``)."""
    from PIL import Image

    height, width = image.shape[:2]
    new_w, new_h = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.LANCZOS))
    sx, sy = new_w / width, new_h / height
    K = np.array(intrinsics, dtype=np.float64)
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return resized, K


def _warp(image: np.ndarray, target_from_source: np.ndarray, size: int) -> np.ndarray:
    """Resample ``image`` through the homography (source pixels -> target pixels) into size x size."""
    from PIL import Image

    # PIL samples output pixel centres at (i + 0.5, j + 0.5) and reads input pixel i over [i, i + 1):
    # its coordinates are OpenCV's + 0.5.
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    unshift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    source_from_target = shift @ np.linalg.inv(target_from_source) @ unshift
    source_from_target /= source_from_target[2, 2]
    warped = Image.fromarray(image).transform((size, size), Image.Transform.PERSPECTIVE,
                                              tuple(source_from_target.ravel()[:8]),
                                              Image.Resampling.BICUBIC, fillcolor=WHITE)
    return np.asarray(warped)


def prepare_view(frame: Frame, size: int, intrinsics: np.ndarray | None = None,
                 fill: float = TRAINING_BOX_FILL) -> PreparedView | None:
    """One frame -> a ``size`` x ``size`` view (module doc); None when no object is found in it.

    ``intrinsics``: the frame's (3, 3) camera in pixels of ``frame.image``; None without a camera.
    """
    if not 0.0 < fill <= 1.0:
        raise ValueError(f"fill must lie in (0, 1], got {fill}")
    image = frame.image
    background = None
    if frame.mask is not None:
        mask = frame.mask
    else:
        background = estimate_background(image)
        if not background.uniform:
            log.warning("%s: the image border is not one colour (spread %.0f of 441); the object may not "
                        "separate from the background: use a plain background or images with alpha",
                        frame.name, background.spread)
        alpha = foreground_alpha(image, background)
        image = on_white(image, alpha)
        mask = alpha > 0.5
    box = object_box(mask)
    if box is None:
        return None

    height, width = image.shape[:2]
    K = nominal_intrinsics(width, height) if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)
    K_inv = np.linalg.inv(K)
    x0, y0, x1, y1 = box
    centre = np.array([(x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0, 1.0])
    Q = np.eye(3) if intrinsics is None else rotation_to_optical_axis(K_inv @ centre)

    # The box corners (pixel edges) and centre as normalized coordinates of the virtual camera.
    corners = np.array([[x0 - 0.5, y0 - 0.5, 1.0], [x1 - 0.5, y0 - 0.5, 1.0],
                        [x0 - 0.5, y1 - 0.5, 1.0], [x1 - 0.5, y1 - 0.5, 1.0]])
    rays = (Q @ K_inv @ np.vstack([corners, centre]).T).T  # (5, 3)
    if (rays[:, 2] <= 1e-9).any():
        return None  # the box spans more than a half-space: no pinhole view holds it
    normalized = rays[:, :2] / rays[:, 2:]
    middle = normalized[4]  # (0, 0) when rotated
    half_extent = float(np.abs(normalized[:4] - middle).max())
    focal = fill * size / (2.0 * max(half_extent, 1e-12))
    K_view = np.array([[focal, 0.0, size / 2.0 - focal * middle[0]],
                       [0.0, focal, size / 2.0 - focal * middle[1]],
                       [0.0, 0.0, 1.0]])

    # Shrink with antialiasing first where the warp would skip source pixels.
    scale = focal / float(np.sqrt(K[0, 0] * K[1, 1]))
    source, K_source = (image, K) if scale >= 0.5 else _resized(image, K, 2.0 * scale)
    view = _warp(source, K_view @ Q @ np.linalg.inv(K_source), size)
    return PreparedView(image=view, intrinsics=K_view, rotation=Q, box=box, background=background)
