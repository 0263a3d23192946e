"""A user's image files or video -> candidate frames: RGB uint8 arrays with their names.

* **Images** (``--images``): files, or folders whose image files are taken in name order. EXIF
  orientation is applied (a phone photo appears as it was shot) unless a camera file records the
  stored pixel size, as COLMAP does (it reads the pixels as stored). An alpha channel is kept as
  the object's mask and the image composited on white, the benchmark renders' background.
* **Video** (``--video``): decoded by the ffmpeg binary of imageio-ffmpeg, which applies the
  rotation a phone records. At most ``max_frames`` frames are kept, spread evenly over the video
  (36 by default, the length of a benchmark trajectory); with cameras, only frames that have one
  are candidates.

Every unreadable or empty input raises :class:`~cadrecon.reconstruct.errors.ReconstructError`
naming the file.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cadrecon.reconstruct.errors import ReconstructError

log = logging.getLogger(__name__)

MAX_FRAMES = 36  # candidates per run: as many frames as a benchmark trajectory has
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class Frame:
    """One candidate frame.

    ``key`` is what camera files refer to: the image path as given, or the video frame number
    (0-based, in decoding order). ``mask`` is the alpha channel's foreground (alpha > 1/2) when
    the file has one.
    """

    key: str | int
    name: str  # for people: the file name, or "frame 12"
    image: np.ndarray  # (H, W, 3) uint8 RGB
    mask: np.ndarray | None = None  # (H, W) bool

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[0])


def image_paths(items: Sequence[str]) -> list[str]:
    """The image files named by ``items`` (files, or folders of image files taken in name order)."""
    paths: list[str] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found = sorted(str(p) for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
            if not found:
                raise ReconstructError(f"image folder {item} holds no image file ({', '.join(IMAGE_SUFFIXES)})")
            paths += found
        elif path.is_file():
            paths.append(str(item))
        else:
            raise ReconstructError(f"image {item}: no such file or folder")
    if not paths:
        raise ReconstructError("no images given")
    return paths


def _composite_on_white(rgba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 4) uint8 -> RGB over white (H, W, 3) uint8 and the mask alpha > 1/2 (H, W)."""
    alpha = rgba[..., 3:4].astype(np.float32) / 255.0
    rgb = rgba[..., :3].astype(np.float32) * alpha + 255.0 * (1.0 - alpha)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8), rgba[..., 3] > 127


def read_image(path: str, stored_size: tuple[int, int] | None = None) -> Frame:
    """One image file -> a :class:`Frame` (key = ``path``).

    ``stored_size`` (width, height): the size a camera file records for this image; when it is
    the stored pixels' size and not the EXIF-rotated one, the stored orientation is kept.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(path) as opened:
            opened.load()
            stored = opened.copy()
    except Image.DecompressionBombError as exc:
        # Pillow's guard against images that decode into gigabytes (Image.MAX_IMAGE_PIXELS);
        # the model sees a few hundred pixels, so a smaller copy loses nothing
        raise ReconstructError(f"image {path}: too many pixels to decode safely ({exc}); pass a downscaled copy, "
                               f"e.g. 4000 px on the long side") from exc
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ReconstructError(f"image {path}: not a readable image ({exc})") from exc
    if stored.width == 0 or stored.height == 0:
        raise ReconstructError(f"image {path}: empty ({stored.width}x{stored.height} pixels)")
    picture = ImageOps.exif_transpose(stored)
    if stored_size is not None and tuple(stored_size) == stored.size != picture.size:
        picture = stored
    if picture.mode in ("I;16", "I;16B", "I;16L", "I"):
        # 16-bit grey: keep the top 8 bits (PIL's own conversion would clip at 255)
        grey = (np.asarray(picture, dtype=np.uint32) >> 8).clip(0, 255).astype(np.uint8)
        return Frame(key=path, name=Path(path).name, image=np.repeat(grey[..., None], 3, axis=2))
    has_alpha = picture.mode in ("RGBA", "LA", "PA") or "transparency" in picture.info
    if has_alpha:
        rgb, mask = _composite_on_white(np.asarray(picture.convert("RGBA")))
        # an alpha channel that is opaque everywhere cuts nothing out: find the background instead
        return Frame(key=path, name=Path(path).name, image=rgb, mask=None if mask.all() else mask)
    return Frame(key=path, name=Path(path).name, image=np.asarray(picture.convert("RGB")).copy())


def read_images(paths: Sequence[str], stored_sizes: dict[str, tuple[int, int]] | None = None) -> list[Frame]:
    """Every file of ``paths`` as a frame (``stored_sizes``: see :func:`read_image`)."""
    stored_sizes = stored_sizes or {}
    return [read_image(path, stored_sizes.get(path)) for path in paths]


def evenly_spaced(candidates: Sequence[int], count: int) -> list[int]:
    """``count`` of the sorted ``candidates`` spread evenly from the first to the last (all if fewer)."""
    candidates = sorted(candidates)
    if len(candidates) <= count:
        return list(candidates)
    positions = np.round(np.linspace(0, len(candidates) - 1, count)).astype(int)
    return [candidates[i] for i in positions]


def _still_image_format(path: str) -> str | None:
    """The format of a still image (PNG, JPEG, ...) that ``path`` holds whatever its name, which
    ffmpeg would decode as a one-frame video; None for anything else (a video included)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return image.format if getattr(image, "n_frames", 1) == 1 else None
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError):
        return None


def video_frame_count(path: str) -> int:
    """The number of frames ffmpeg decodes from ``path``."""
    import imageio_ffmpeg

    if not Path(path).is_file():
        raise ReconstructError(f"video {path}: no such file")
    still = _still_image_format(path)
    if still:
        raise ReconstructError(f"video {path}: a still {still} image, not a video (give photos with --images)")
    try:
        count, _ = imageio_ffmpeg.count_frames_and_secs(path)
    except (RuntimeError, OSError, ValueError) as exc:
        message = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise ReconstructError(f"video {path}: not a readable video ({message})") from exc
    if not count:
        raise ReconstructError(f"video {path}: holds no video frame")
    return int(count)


def _decoded_frames(path: str) -> Iterable[tuple[int, np.ndarray]]:
    """(frame number, (H, W, 3) uint8) for every frame of the video, in order."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(path, pix_fmt="rgb24")
    try:
        meta = next(reader)
        width, height = meta["size"]
        for number, data in enumerate(reader):
            yield number, np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
    except (RuntimeError, OSError, ValueError, StopIteration) as exc:
        raise ReconstructError(f"video {path}: decoding failed ({exc})") from exc
    finally:
        reader.close()  # stops ffmpeg when we leave early


def read_video(path: str, max_frames: int = MAX_FRAMES, frame_numbers: Iterable[int] | None = None,
               frame_count: int | None = None) -> list[Frame]:
    """Up to ``max_frames`` frames of the video spread evenly over it, as :class:`Frame` s
    (key = frame number). ``frame_numbers``: the only frames that may be chosen (those with a camera);
    ``frame_count``: :func:`video_frame_count` of ``path`` when the caller has it (counting decodes
    the whole video once)."""
    if max_frames < 1:
        raise ReconstructError(f"max_frames must be >= 1, got {max_frames}")
    count = video_frame_count(path) if frame_count is None else frame_count
    if frame_numbers is None:
        candidates = list(range(count))
    else:
        candidates = sorted(set(int(n) for n in frame_numbers))
        outside = [n for n in candidates if not 0 <= n < count]
        if outside:
            more = f" and {len(outside) - 1} more" if len(outside) > 1 else ""
            raise ReconstructError(f"video {path} has {count} frames (0..{count - 1}), but cameras are given for "
                                   f"frame {outside[0]}{more}")
    wanted = evenly_spaced(candidates, max_frames)
    last = wanted[-1]
    keep = set(wanted)
    frames = []
    for number, image in _decoded_frames(path):
        if number in keep:
            frames.append(Frame(key=number, name=f"frame {number}", image=image.copy()))
        if number >= last:
            break
    if not frames:
        raise ReconstructError(f"video {path}: no frame could be decoded")
    if len(frames) < len(wanted):
        log.warning("video %s: %d of the %d chosen frames could not be decoded (ffmpeg counted %d frames)",
                    path, len(wanted) - len(frames), len(wanted), count)
    return frames
