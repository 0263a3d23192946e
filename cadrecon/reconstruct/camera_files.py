"""Camera files -> per-frame OpenCV cameras, and the scale the model was trained with.

Three formats are read (``--cameras PATH``; the format is recognized from the content):

**cadrecon's own JSON** (``"format": "cadrecon-cameras/1"``)::

    {
      "format": "cadrecon-cameras/1",
      "width": 1920, "height": 1080,                  # optional defaults for every frame
      "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],     # optional default, pixels
      "frames": [
        {"file": "IMG_0001.jpg",                      # or "index": 0 (see below)
         "camera_from_world": [[r11, r12, r13, t1],
                               [r21, r22, r23, t2],
                               [r31, r32, r33, t3]],
         "K": [[...]], "width": 1920, "height": 1080}  # per-frame values override the defaults
      ]
    }

``camera_from_world`` is the 3x4 extrinsic matrix [R|t] mapping world points into the camera,
OpenCV axes (x right, y down, z forward). ``K`` is in pixels of a ``width`` x ``height`` image
with OpenCV's pixel convention (integer coordinates at pixel centres); when the image given is
another size of the same aspect ratio, K is rescaled to it. Frames are named either by ``file``
(matched to ``--images`` by relative path, file name or, for a name without suffix, its stem) or
by ``index``: the position in ``--images`` (after folders are expanded in name order) or the frame
number of ``--video`` (0-based, in decoding order). One file uses one kind of name.

**COLMAP text model**: the folder holding ``cameras.txt`` and ``images.txt`` (or either file).
Models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV; lens distortion is ignored with a
warning (undistort the images with ``colmap image_undistorter`` for exact geometry). Poses are
COLMAP's world-to-camera quaternion (w, x, y, z) and translation, already OpenCV axes; principal
points move by -0.5 px (COLMAP puts the first pixel's centre at 0.5). Images match by name.

**NeRF-style** ``transforms.json`` (instant-ngp / nerfstudio / the NeRF synthetic scenes):
``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up, z backward), turned into
OpenCV camera-from-world; intrinsics from ``fl_x``/``fl_y``/``cx``/``cy`` with ``w``/``h``
(principal point -0.5 px, nerfstudio's convention is COLMAP's), or from ``camera_angle_x`` (and
``camera_angle_y``) with the principal point at the image centre. Keys may be per frame.
Frames match by ``file_path``.

**Scale.** The model takes cameras relative to the first selected view, so only the translation
scale of the user's world matters. The benchmark's cameras stand at ``r / sin(atan(fill *
tan(fov / 2)))`` from the object's centre (:class:`~cadrecon.render.trajectory.HandheldOrbit`:
``fill`` = 0.85 of the half image is covered by the bounding sphere of radius r), with r of a
DeepCAD-normalized model typically :data:`TRAINING_RADIUS`. :func:`normalize_cameras` moves the
world origin to the point the cameras look at and scales it so that the mean camera distance to
it equals that training distance for each prepared view's field of view (views are cropped so the
object fills them as in training, so the same relation holds).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from cadrecon.io import read_json
from cadrecon.reconstruct.errors import ReconstructError

log = logging.getLogger(__name__)

OUR_FORMAT = "cadrecon-cameras/1"
# Median bounding-sphere radius of the 21 DeepCAD fixture models, normalized as DeepCAD does
# (max |coord| = 0.75; range 0.38..1.07; benchmarks/results/reconstruct.md).
TRAINING_RADIUS = 0.76
# COLMAP camera models: name -> parameter names (the first are the pinhole ones)
COLMAP_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips the camera's y and z axes
# What a real camera file can hold; beyond these a value is a unit or export error, and it would
# overflow the normalization (a camera at 1e300) or divide by ~0 (a focal length of 1e-300).
MAX_TRANSLATION = 1e6  # |t| in the file's units (a km scene in mm)
FIELD_OF_VIEW_DEG = (0.1, 170.0)  # horizontal and vertical, from K and the image size


@dataclass(frozen=True)
class FrameCamera:
    """One frame's camera: extrinsics always; intrinsics as a pixel matrix for ``image_size``,
    or only as fields of view (radians) to be applied to the actual image."""

    extrinsics: np.ndarray  # (3, 4) camera-from-world, OpenCV axes
    intrinsics: np.ndarray | None = None  # (3, 3) pixels
    image_size: tuple[int, int] | None = None  # (width, height) the intrinsics refer to
    fov_x: float | None = None
    fov_y: float | None = None

    def intrinsics_for(self, size: tuple[int, int], where: str) -> np.ndarray:
        """(3, 3) pixel intrinsics for an image of ``size`` (width, height)."""
        width, height = size
        if self.intrinsics is None:
            fx = 0.5 * width / math.tan(self.fov_x / 2.0)
            fy = fx if self.fov_y is None else 0.5 * height / math.tan(self.fov_y / 2.0)
            return np.array([[fx, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])
        K = np.array(self.intrinsics, dtype=np.float64)
        if self.image_size is None or tuple(self.image_size) == (width, height):
            return K
        camera_w, camera_h = self.image_size
        sx, sy = width / camera_w, height / camera_h
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise ReconstructError(f"{where}: its camera is for a {camera_w}x{camera_h} image, but the image is "
                                   f"{width}x{height} (another aspect ratio)")
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return K


@dataclass(frozen=True)
class CameraFile:
    """The cameras of one file, named by file (``keyed_by="file"``) or by index."""

    path: str
    format: str  # "cadrecon" | "colmap" | "transforms"
    keyed_by: str  # "file" | "index"
    cameras: dict[Any, FrameCamera]


# ------------------------------------------------------------------------------ checks
def _matrix(value: Any, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ReconstructError(f"{what}: not a {shape[0]}x{shape[1]} matrix of numbers") from exc
    if array.shape != shape:
        raise ReconstructError(f"{what}: expected a {shape[0]}x{shape[1]} matrix, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ReconstructError(f"{what}: holds a non-finite number")
    return array


def _number(value: Any, what: str) -> float:
    """A finite number of a JSON field (not a bool, string or list)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ReconstructError(f"{what}: expected a finite number, got {value!r}")
    return float(value)


def _checked_translation(translation: np.ndarray, what: str) -> None:
    if np.abs(translation).max() > MAX_TRANSLATION:
        raise ReconstructError(f"{what}: translation {translation.tolist()} is beyond +-{MAX_TRANSLATION:g}; "
                               f"give the cameras in a unit where the scene spans less")


def _checked_rotation(rotation: np.ndarray, what: str) -> None:
    # entries of a rotation are within [-1, 1]: larger ones fail here without overflowing R R^T
    error = np.abs(rotation @ rotation.T - np.eye(3)).max() if np.abs(rotation).max() <= 2.0 else math.inf
    if error > 1e-3 or np.linalg.det(rotation) < 0:
        raise ReconstructError(f"{what}: the 3x3 part is not a rotation (|R R^T - I| = {error:.2g}, "
                               f"det {np.linalg.det(rotation):.3g}); is it camera-to-world, or scaled?")


def _checked_intrinsics(K: np.ndarray, size: tuple[int, int], what: str) -> np.ndarray:
    """(3, 3) pixel intrinsics of a ``size`` (width, height) image, finite, with a field of view
    in :data:`FIELD_OF_VIEW_DEG`."""
    if not np.isfinite(K).all() or not K[0, 0] > 0 or not K[1, 1] > 0 or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-6:
        raise ReconstructError(f"{what}: not pixel intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                               f"finite fx, fy > 0: {K.tolist()}")
    low, high = FIELD_OF_VIEW_DEG
    for axis, (focal, pixels) in enumerate(zip((K[0, 0], K[1, 1]), size)):
        fov = math.degrees(2.0 * math.atan(0.5 * pixels / focal))
        if not low < fov < high:
            raise ReconstructError(f"{what}: f{'xy'[axis]} = {focal:.6g} px gives a {fov:.4g} degree field of view "
                                   f"over {pixels} px, outside ({low:g}, {high:g}); is it in pixels of this image?")
    return K


def _size(width: Any, height: Any, what: str) -> tuple[int, int]:
    if isinstance(width, bool) or isinstance(height, bool) or not all(
            isinstance(v, (int, float)) and v > 0 and float(v).is_integer() for v in (width, height)):
        raise ReconstructError(f"{what}: width and height must be positive integers, got {width!r} x {height!r}")
    return int(width), int(height)


# ------------------------------------------------------------------------------ formats
def read_our_cameras(path: Path, data: Mapping[str, Any]) -> CameraFile:
    """cadrecon's JSON (module doc)."""
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ReconstructError(f"camera file {path}: 'frames' must be a non-empty list")
    cameras: dict[Any, FrameCamera] = {}
    kinds = set()
    for i, entry in enumerate(frames):
        what = f"camera file {path}, frames[{i}]"
        if not isinstance(entry, dict):
            raise ReconstructError(f"{what}: not an object")
        named = [key for key in ("file", "index") if key in entry]
        if len(named) != 1:
            raise ReconstructError(f"{what}: needs exactly one of 'file' and 'index', got {named or 'neither'}")
        kind = named[0]
        kinds.add(kind)
        key = entry[kind]
        if kind == "index" and (isinstance(key, bool) or not isinstance(key, int) or key < 0):
            raise ReconstructError(f"{what}: 'index' must be a non-negative integer, got {key!r}")
        if kind == "file" and (not isinstance(key, str) or not key):
            raise ReconstructError(f"{what}: 'file' must be a non-empty string, got {key!r}")
        if key in cameras:
            raise ReconstructError(f"{what}: {kind} {key!r} appears twice")
        if "camera_from_world" not in entry:
            raise ReconstructError(f"{what}: no 'camera_from_world'")
        extrinsics = _matrix(entry["camera_from_world"], (3, 4), f"{what}.camera_from_world")
        _checked_rotation(extrinsics[:, :3], f"{what}.camera_from_world")
        _checked_translation(extrinsics[:, 3], f"{what}.camera_from_world")
        K = entry.get("K", data.get("K"))
        if K is None:
            raise ReconstructError(f"{what}: no 'K' (per frame or at the top level)")
        width, height = entry.get("width", data.get("width")), entry.get("height", data.get("height"))
        if width is None or height is None:
            raise ReconstructError(f"{what}: no 'width'/'height' (the image size K refers to)")
        size = _size(width, height, what)
        K = _checked_intrinsics(_matrix(K, (3, 3), f"{what}.K"), size, f"{what}.K")
        cameras[key] = FrameCamera(extrinsics, K, size)
    if len(kinds) > 1:
        raise ReconstructError(f"camera file {path}: frames are named by 'file' in some entries and by 'index' "
                               f"in others; use one")
    return CameraFile(str(path), "cadrecon", kinds.pop(), cameras)


def _colmap_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ReconstructError(f"COLMAP file {path}: cannot be read ({exc})") from exc


def _numbers(tokens: Sequence[str], what: str) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise ReconstructError(f"{what}: expected numbers, got {' '.join(tokens)!r}") from exc
    if not all(math.isfinite(v) for v in values):
        raise ReconstructError(f"{what}: expected finite numbers, got {' '.join(tokens)!r}")
    return values


def _integer(token: str, what: str) -> int:
    try:
        return int(token)
    except ValueError as exc:
        raise ReconstructError(f"{what}: expected an integer id, got {token!r}") from exc


def _colmap_intrinsics(model: str, params: list[float], size: tuple[int, int], what: str
                       ) -> tuple[np.ndarray, dict[str, float]]:
    names = COLMAP_MODELS[model]
    values = dict(zip(names, params))
    fx = values.get("fx", values.get("f"))
    fy = values.get("fy", values.get("f"))
    # COLMAP's first pixel centre is at 0.5, OpenCV's at 0
    K = np.array([[fx, 0.0, values["cx"] - 0.5], [0.0, fy, values["cy"] - 0.5], [0.0, 0.0, 1.0]])
    distortion = {name: value for name, value in values.items() if name not in ("f", "fx", "fy", "cx", "cy")}
    return _checked_intrinsics(K, size, what), distortion


def quaternion_wxyz_to_matrix(q: Sequence[float]) -> np.ndarray:
    """A (w, x, y, z) quaternion, normalized here -> its (3, 3) rotation matrix."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.abs(q).max()  # first to order 1: the norm of (1e300, 1e300, 0, 0) would overflow
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def read_colmap(folder: Path) -> CameraFile:
    """A COLMAP text model (module doc)."""
    cameras_txt, images_txt = folder / "cameras.txt", folder / "images.txt"
    if not cameras_txt.is_file() or not images_txt.is_file():
        if (folder / "cameras.bin").is_file():
            raise ReconstructError(f"COLMAP model {folder} is binary; convert it to text with `colmap model_converter "
                                   f"--input_path {folder} --output_path {folder} --output_type TXT`")
        raise ReconstructError(f"COLMAP model {folder}: needs cameras.txt and images.txt")
    intrinsics: dict[int, tuple[np.ndarray, tuple[int, int]]] = {}
    for number, line in enumerate(_colmap_lines(cameras_txt), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        what = f"{cameras_txt}:{number}"
        if len(tokens) < 4:
            raise ReconstructError(f"{what}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        model = tokens[1]
        if model not in COLMAP_MODELS:
            raise ReconstructError(f"{what}: camera model {model} is not supported (supported: "
                                   f"{', '.join(COLMAP_MODELS)}); undistort the images with `colmap image_undistorter`")
        params = _numbers(tokens[4:], what)
        if len(params) != len(COLMAP_MODELS[model]):
            raise ReconstructError(f"{what}: {model} takes {len(COLMAP_MODELS[model])} parameters "
                                   f"({' '.join(COLMAP_MODELS[model])}), got {len(params)}")
        size = _size(*_numbers(tokens[2:4], what), what)
        K, distortion = _colmap_intrinsics(model, params, size, what)
        if any(abs(v) > 0 for v in distortion.values()):
            log.warning("COLMAP camera %s (%s) has lens distortion %s: ignored; for exact geometry undistort the "
                        "images (colmap image_undistorter) and pass those", tokens[0], model,
                        ", ".join(f"{k}={v:.3g}" for k, v in distortion.items()))
        intrinsics[_integer(tokens[0], what)] = (K, size)

    cameras: dict[Any, FrameCamera] = {}
    lines = _colmap_lines(images_txt)
    index = 0
    while index < len(lines):
        line = lines[index].strip()
        index += 1
        if not line or line.startswith("#"):
            continue
        what = f"{images_txt}:{index}"
        tokens = line.split()
        if len(tokens) < 10:
            raise ReconstructError(f"{what}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        values = _numbers(tokens[1:8], what)
        camera_id, name = _integer(tokens[8], what), " ".join(tokens[9:])
        index += 1  # the next line lists the image's 2-D points (possibly empty)
        if camera_id not in intrinsics:
            raise ReconstructError(f"{what}: image {name} uses camera {camera_id}, which {cameras_txt} does not define")
        if np.abs(values[0:4]).max() < 1e-6:
            raise ReconstructError(f"{what}: quaternion {values[0:4]} is (nearly) zero, not a rotation")
        rotation = quaternion_wxyz_to_matrix(values[0:4])
        _checked_translation(np.asarray(values[4:7]), what)
        extrinsics = np.concatenate([rotation, np.asarray(values[4:7])[:, None]], axis=1)
        K, size = intrinsics[camera_id]
        cameras[name] = FrameCamera(extrinsics, K, size)
    if not cameras:
        raise ReconstructError(f"COLMAP model {folder}: {images_txt} lists no image")
    return CameraFile(str(folder), "colmap", "file", cameras)


def read_transforms(path: Path, data: Mapping[str, Any]) -> CameraFile:
    """A NeRF-style transforms.json (module doc)."""
    frames = data["frames"]
    cameras: dict[Any, FrameCamera] = {}
    for i, entry in enumerate(frames):
        what = f"camera file {path}, frames[{i}]"
        if not isinstance(entry, dict) or "transform_matrix" not in entry or "file_path" not in entry:
            raise ReconstructError(f"{what}: needs 'file_path' and 'transform_matrix'")

        def value(key: str) -> Any:
            return entry.get(key, data.get(key))

        camera_to_world = _matrix(entry["transform_matrix"], (4, 4), f"{what}.transform_matrix")
        if np.abs(camera_to_world[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
            raise ReconstructError(f"{what}.transform_matrix: the last row must be [0, 0, 0, 1], got "
                                   f"{camera_to_world[3].tolist()}")
        _checked_rotation(camera_to_world[:3, :3], f"{what}.transform_matrix")
        _checked_translation(camera_to_world[:3, 3], f"{what}.transform_matrix")
        extrinsics = np.linalg.inv(camera_to_world @ GL_TO_CV)[:3]
        if any(value(k) not in (None, 0, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")):
            log.warning("%s: lens distortion ignored; for exact geometry pass undistorted images", what)
        if value("fl_x") is not None:
            if value("w") is None or value("h") is None:
                raise ReconstructError(f"{what}: 'fl_x' needs the image size 'w' and 'h'")
            width, height = _size(value("w"), value("h"), what)
            fx = _number(value("fl_x"), f"{what}.fl_x")
            fy = _number(value("fl_y"), f"{what}.fl_y") if value("fl_y") is not None else fx
            cx = _number(value("cx"), f"{what}.cx") - 0.5 if value("cx") is not None else width / 2.0
            cy = _number(value("cy"), f"{what}.cy") - 0.5 if value("cy") is not None else height / 2.0
            K = _checked_intrinsics(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), (width, height), what)
            camera = FrameCamera(extrinsics, K, (width, height))
        elif value("camera_angle_x") is not None:
            fov_x = _number(value("camera_angle_x"), f"{what}.camera_angle_x")
            fov_y = None if value("camera_angle_y") is None else _number(value("camera_angle_y"),
                                                                          f"{what}.camera_angle_y")
            low, high = np.radians(FIELD_OF_VIEW_DEG)
            if not all(low < fov < high for fov in (fov_x, fov_y) if fov is not None):
                raise ReconstructError(f"{what}: camera_angle_x/_y must be in ({low:.4g}, {high:.4g}) radians "
                                       f"({FIELD_OF_VIEW_DEG[0]:g} to {FIELD_OF_VIEW_DEG[1]:g} degrees)")
            camera = FrameCamera(extrinsics, fov_x=fov_x, fov_y=fov_y)
        else:
            raise ReconstructError(f"{what}: no intrinsics ('fl_x' with 'w'/'h', or 'camera_angle_x')")
        name = str(entry["file_path"])
        if name in cameras:
            raise ReconstructError(f"{what}: file_path {name!r} appears twice")
        cameras[name] = camera
    return CameraFile(str(path), "transforms", "file", cameras)


def read_camera_file(path: str) -> CameraFile:
    """Recognize and read a camera file or COLMAP folder (module doc)."""
    location = Path(path)
    if location.is_dir():
        return read_colmap(location)
    if not location.is_file():
        raise ReconstructError(f"camera file {path}: no such file or folder")
    if location.name in ("cameras.txt", "images.txt"):
        return read_colmap(location.parent)
    data = read_json(location, "camera file", ReconstructError) if location.suffix.lower() == ".json" else None
    if isinstance(data, dict) and data.get("format") == OUR_FORMAT:
        return read_our_cameras(location, data)
    if isinstance(data, dict) and "format" not in data and isinstance(data.get("frames"), list) and data["frames"] \
            and all(isinstance(f, dict) and "transform_matrix" in f for f in data["frames"]):
        return read_transforms(location, data)
    found = (f"format {data.get('format')!r}" if isinstance(data, dict) and "format" in data
             else "a JSON file of another kind" if data is not None else f"a {location.suffix or 'suffix-less'} file")
    raise ReconstructError(f"camera file {path}: unknown camera format ({found}); known: cadrecon's JSON "
                           f"(\"format\": \"{OUR_FORMAT}\"), a COLMAP text model (folder with cameras.txt and "
                           f"images.txt), a NeRF transforms.json")


# ------------------------------------------------------------------------------ matching
def _image_name_matches(path: str, name: str) -> int:
    """How well camera entry ``name`` names image ``path``: 3 path suffix, 2 file name, 1 stem, 0 not."""
    image = PurePosixPath(Path(path).as_posix())
    entry = PurePosixPath(name[2:] if name.startswith("./") else name)
    if image.parts[-len(entry.parts):] == entry.parts:
        return 3 if len(entry.parts) > 1 else 2
    if image.name == entry.name:
        return 2
    return 1 if not entry.suffix and image.stem == entry.name else 0


def cameras_for_images(camera_file: CameraFile, paths: Sequence[str]) -> list[FrameCamera]:
    """The camera of every image of ``paths``, in order; ReconstructError if one is missing."""
    if camera_file.keyed_by == "index":
        indices = sorted(camera_file.cameras)
        if indices != list(range(len(paths))):
            raise ReconstructError(f"camera file {camera_file.path} has cameras for {len(indices)} frames (indices "
                                   f"{indices[0]}..{indices[-1]}), but {len(paths)} images are given: the camera count "
                                   f"must match the frames (index i is the i-th image)")
        return [camera_file.cameras[i] for i in range(len(paths))]
    chosen: list[FrameCamera] = []
    missing: list[str] = []
    used: dict[str, str] = {}
    for path in paths:
        scores = {name: _image_name_matches(path, name) for name in camera_file.cameras}
        best = max(scores.values())
        names = [name for name, score in scores.items() if score == best] if best else []
        if not names:
            missing.append(path)
            continue
        if len(names) > 1:
            raise ReconstructError(f"camera file {camera_file.path}: image {path} matches several cameras "
                                   f"({', '.join(names[:3])}); name the images by their relative paths")
        if names[0] in used:
            raise ReconstructError(f"camera file {camera_file.path}: images {used[names[0]]} and {path} both match "
                                   f"camera {names[0]!r}")
        used[names[0]] = path
        chosen.append(camera_file.cameras[names[0]])
    if missing:
        examples = ", ".join(list(camera_file.cameras)[:3])
        raise ReconstructError(f"camera file {camera_file.path} has no camera for {len(missing)} of the {len(paths)} "
                               f"images (first: {missing[0]}); it names {len(camera_file.cameras)} images, e.g. "
                               f"{examples}")
    unused = len(camera_file.cameras) - len(chosen)
    if unused:
        log.info("camera file %s: %d cameras belong to images not given", camera_file.path, unused)
    return chosen


def cameras_for_video(camera_file: CameraFile, frame_count: int | None = None,
                      video: str | None = None) -> dict[int, FrameCamera]:
    """Frame number -> camera; only index-named cameras can name video frames. With
    ``frame_count`` (the video's, as ffmpeg counts it), every index must be one of its frames,
    counted from 0: a ReconstructError names the camera file and the first index that is not."""
    if camera_file.keyed_by != "index":
        raise ReconstructError(f"camera file {camera_file.path} ({camera_file.format}) names its frames by file; "
                               f"with --video, use cadrecon's JSON with \"index\" = the frame number, or extract "
                               f"the frames as images and pass --images")
    if frame_count is not None:
        _check_video_indices(camera_file, frame_count, video)
    return dict(camera_file.cameras)


def _check_video_indices(camera_file: CameraFile, frame_count: int, video: str | None) -> None:
    """Every index a frame of a ``frame_count``-frame video: 0..frame_count-1 (module doc). The
    largest equal to the count is the sign of 1-based frame numbers; far beyond, of timestamps."""
    indices = sorted(camera_file.cameras)
    last = frame_count - 1
    where = f"camera file {camera_file.path}"
    negative = [i for i in indices if i < 0]  # refused when read already; kept for other readers
    if negative:
        raise ReconstructError(f"{where}: frame index {negative[0]} is negative: video frames are counted from 0")
    outside = [i for i in indices if i > last]
    if not outside:
        return
    more = f" (and {len(outside) - 1} more, up to {outside[-1]})" if len(outside) > 1 else ""
    of = f"video {video}" if video else "the video"
    if outside[-1] == frame_count:
        why = (f"frames are counted from 0, so the largest index, {frame_count}, is the frame count "
               f"(1-based frame numbers? subtract 1)")
    else:
        why = "an index is the frame's number in decoding order, counted from 0, not timestamps"
    raise ReconstructError(f"{where}: frame index {outside[0]}{more} is past the last frame of {of} "
                           f"({frame_count} frames, 0..{last}): {why}")


# ------------------------------------------------------------------------------ scale
@dataclass(frozen=True)
class Normalization:
    """How the user's world was mapped into the model's: X_model = scale * (X_user - look_at)."""

    scale: float
    look_at: tuple[float, float, float]  # in the user's world
    mean_distance: float  # of the cameras to ``look_at``, user units
    target_distance: float  # the training distance it was scaled to


def training_distance(focal: float, size: int) -> float:
    """Camera-to-centre distance of a benchmark view with focal ``focal`` px and ``size`` px images."""
    from cadrecon.render.trajectory import HandheldOrbit

    half_angle = math.atan(HandheldOrbit().fill * (size / 2.0) / focal)
    return TRAINING_RADIUS / math.sin(half_angle)


def normalize_cameras(extrinsics: np.ndarray, intrinsics: np.ndarray, size: int
                      ) -> tuple[np.ndarray, Normalization]:
    """(V, 3, 4) camera-from-world of the prepared views, their (V, 3, 3) intrinsics and image
    side -> extrinsics in the model's scale (module doc) and what was done."""
    from cadrecon.selection.gad import CameraLayout

    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    focal = np.sqrt(intrinsics[:, 0, 0] * intrinsics[:, 1, 1])
    target = float(np.mean([training_distance(f, size) for f in focal]))
    layout = CameraLayout.from_extrinsics(extrinsics)
    offsets = layout.target - layout.centers  # (V, 3)
    distance = float(np.linalg.norm(offsets, axis=1).mean())
    if len(extrinsics) > 1 and (np.einsum("vi,vi->v", offsets, layout.axes) <= 0).any():
        log.warning("the cameras do not all look towards one point: the scale of their translations is a guess")
    if distance <= 1e-9:  # one camera (or all at one spot): relative poses carry no translation
        scale = 1.0
    else:
        scale = target / distance
    rotations, translations = extrinsics[:, :, :3], extrinsics[:, :, 3]
    moved = scale * (translations + rotations @ layout.target)  # t' = s (t + R c)
    normalized = np.concatenate([rotations, moved[:, :, None]], axis=2)
    return normalized, Normalization(scale=float(scale), look_at=tuple(float(v) for v in layout.target),
                                     mean_distance=distance, target_distance=target)
