"""A hand-held video fixture for ``cadrecon reconstruct``: a synthetic part filmed in the ``photo``
style along a hand-held orbit, saved as an mp4, with the cameras a structure-from-motion run would
hand back: the true poses with noise on them.

    python benchmarks/make_handheld_video.py -o runs/handheld [--index 3 --seed 11 --frames 36
        --width 320 --height 240 --fps 12 --rotation-noise-deg 0.5 --translation-noise 0.01]

Writes into OUT:

``video.mp4``       the FRAMES views (H.264 through imageio-ffmpeg, the ffmpeg that ships with cadrecon)
``frames/``         the video's frames as ffmpeg extracts them (``ffmpeg -i video.mp4 frames/%04d.png``:
                    ``0001.png`` is frame 0), the images a COLMAP run on the video would see
``sparse/``         a COLMAP text model of those frames (``cameras.txt``: one PINHOLE camera;
                    ``images.txt``: one noisy pose per frame, named ``0001.png`` ...), for
                    ``cadrecon reconstruct --images OUT/frames --cameras OUT/sparse``
``cameras.json``    the same noisy cameras in cadrecon's JSON, frames named by ``index`` (the video's
                    frame number from 0), for ``cadrecon reconstruct --video OUT/video.mp4
                    --cameras OUT/cameras.json`` (a COLMAP model names files, and ``--video``
                    takes only index-named cameras: cadrecon/reconstruct/camera_files.py)
``truth.npy``       the part's program, DeepCAD's (N, 17) vector, in the frame the cameras' world is
``fixture.json``    how it was made: the program's id, the trajectory, the style's record (every
                    view's blur), the pose noise drawn per frame

The pose noise: each camera is turned by a rotation about a uniformly random axis whose angle is
``|N(0, rotation_noise_deg)|`` and its centre moved by a Gaussian vector whose RMS length is
``translation_noise`` times that camera's distance to the part (per axis sigma = that / sqrt(3)),
the errors of a good SfM run. On top, the whole rig is in an arbitrary gauge as SfM returns it:
scaled by ``world_scale`` and shifted by ``world_shift`` (the part's program is not; reconstruct
normalises the cameras' scale and look-at point, so only the noise reaches the model). The world's
axes are kept (z up, as the quickstart model was trained): a real COLMAP model would need to be
turned to gravity first (README, "Cameras from COLMAP").
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

GAUGE_SCALE = 3.7  # SfM's arbitrary unit
GAUGE_SHIFT = (1.5, -0.75, 0.4)  # and origin


@dataclass(frozen=True)
class HandheldFixture:
    folder: Path
    video: Path
    frames: Path
    sparse: Path
    cameras_json: Path
    program: np.ndarray  # (N, 17), the truth
    intrinsics: np.ndarray  # (3, 3), the video's pixels
    true_extrinsics: np.ndarray  # (V, 3, 4) in the program's frame
    noisy_extrinsics: np.ndarray  # (V, 3, 4) in the SfM gauge, as written


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def matrix_to_quaternion_wxyz(rotation: np.ndarray) -> list[float]:
    """A rotation matrix -> COLMAP's unit quaternion (w, x, y, z), w >= 0 (Shepperd's method)."""
    m = rotation
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q) / np.linalg.norm(q)
    return (q if q[0] >= 0 else -q).tolist()


def noisy_poses(extrinsics: np.ndarray, target: np.ndarray, rotation_noise_deg: float, translation_noise: float,
                rng: np.random.Generator, scale: float = GAUGE_SCALE,
                shift: tuple[float, float, float] = GAUGE_SHIFT) -> tuple[np.ndarray, list[dict]]:
    """(V, 3, 4) true camera-from-world -> the noisy ones in the SfM gauge, and each frame's error."""
    out, errors = [], []
    for pose in extrinsics:
        rotation, translation = pose[:, :3], pose[:, 3]
        centre = -rotation.T @ translation
        angle = abs(rng.normal(0.0, np.radians(rotation_noise_deg)))
        turned = rotation_about(rng.normal(size=3), angle) @ rotation
        distance = float(np.linalg.norm(centre - target))
        offset = rng.normal(0.0, translation_noise * distance / np.sqrt(3.0), 3)
        moved = scale * (centre + offset) + np.asarray(shift)
        out.append(np.concatenate([turned, (-turned @ moved)[:, None]], axis=1))
        errors.append({"rotation_deg": float(np.degrees(angle)),
                       "centre_offset_share_of_distance": float(np.linalg.norm(offset) / distance)})
    return np.stack(out), errors


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    import imageio_ffmpeg

    height, width = frames.shape[1:3]
    writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, quality=8, macro_block_size=1)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def extract_frames(video: Path, folder: Path) -> list[str]:
    """Every frame of ``video`` as ``folder/0001.png`` ... (ffmpeg's ``%04d.png``: 1-based)."""
    import imageio_ffmpeg
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    width, height = meta["size"]
    names = []
    for number, buffer in enumerate(reader, start=1):
        name = f"{number:04d}.png"
        Image.fromarray(np.frombuffer(buffer, np.uint8).reshape(height, width, 3)).save(folder / name)
        names.append(name)
    return names


def write_colmap(folder: Path, intrinsics: np.ndarray, extrinsics: np.ndarray, names: list[str],
                 size: tuple[int, int]) -> None:
    """COLMAP's text model: one PINHOLE camera (COLMAP's principal point is OpenCV's + 0.5 px),
    one image per frame with no 2-D points."""
    folder.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2] + 0.5, intrinsics[1, 2] + 0.5
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE {size[0]} {size[1]} {fx:.10g} {fy:.10g} {cx:.10g} {cy:.10g}\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for number, (pose, name) in enumerate(zip(extrinsics, names), start=1):
        q = matrix_to_quaternion_wxyz(pose[:, :3])
        lines += [" ".join([str(number), *(f"{v:.12g}" for v in (*q, *pose[:, 3])), "1", name]), ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")


def write_our_cameras(path: Path, intrinsics: np.ndarray, extrinsics: np.ndarray, size: tuple[int, int]) -> None:
    frames = [{"index": i, "camera_from_world": pose.tolist()} for i, pose in enumerate(extrinsics)]
    path.write_text(json.dumps({"format": "cadrecon-cameras/1", "width": size[0], "height": size[1],
                                "K": intrinsics.tolist(), "frames": frames}, indent=1))


def make_fixture(out: str | Path, *, index: int = 3, seed: int = 11, frames: int = 36, width: int = 320,
                 height: int = 240, fps: float = 12.0, rotation_noise_deg: float = 0.5,
                 translation_noise: float = 0.01, style: str = "photo", preset: str = "quickstart",
                 noise_seed: int = 0) -> HandheldFixture:
    """Program ``index`` of the synthetic stream ``seed`` filmed along a hand-held orbit (module doc)."""
    from cadrecon.cad.kernel import build_solid
    from cadrecon.cad.mesh import tessellate
    from cadrecon.cad.sequence import CADSequence
    from cadrecon.cad.synth import SynthConfig, synthesize
    from cadrecon.data.sample_job import render_tessellation
    from cadrecon.render import HandheldOrbit, build_renderer
    from cadrecon.render.styles import build_style

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    program = synthesize(index, seed, SynthConfig.preset(preset))
    built = build_solid(CADSequence.from_vector(program.vector).to_geometry())
    if not built.valid:
        raise RuntimeError(f"{program.id} does not build: {built.reason}")
    mesh = tessellate(built.shape, render_tessellation(min(width, height)))
    trajectory = HandheldOrbit(num_views=frames).sample(seed * 1000 + index, (height, width), points=mesh.vertices)
    renderer = build_renderer("egl", fallback_to_raycast=False)
    views = build_style(style).render(renderer, mesh, trajectory, seed=seed * 1000 + index)
    intrinsics, extrinsics = trajectory.intrinsics(), trajectory.extrinsics()

    video = out / "video.mp4"
    write_video(video, views.rgb, fps)
    names = extract_frames(video, out / "frames")
    if len(names) != frames:
        raise RuntimeError(f"{video}: ffmpeg decoded {len(names)} frames, {frames} were written")
    rng = np.random.default_rng(noise_seed)
    noisy, errors = noisy_poses(extrinsics, np.asarray(trajectory.center), rotation_noise_deg, translation_noise, rng)
    write_colmap(out / "sparse", intrinsics[0], noisy, names, (width, height))
    write_our_cameras(out / "cameras.json", intrinsics[0], noisy, (width, height))
    np.save(out / "truth.npy", program.vector)
    (out / "fixture.json").write_text(json.dumps({
        "program": {"id": program.id, "seed": seed, "index": index, "preset": preset, "features": program.features},
        "video": {"frames": frames, "width": width, "height": height, "fps": fps},
        "trajectory": trajectory.to_dict(), "style": views.record,
        "pose_noise": {"rotation_noise_deg": rotation_noise_deg, "translation_noise": translation_noise,
                       "noise_seed": noise_seed, "gauge": {"scale": GAUGE_SCALE, "shift": list(GAUGE_SHIFT)},
                       "per_frame": errors}}, indent=1))
    return HandheldFixture(out, video, out / "frames", out / "sparse", out / "cameras.json", program.vector,
                           intrinsics[0], extrinsics, noisy)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--out", required=True)
    defaults = {f: v for f, v in make_fixture.__kwdefaults__.items()}
    for name, value in defaults.items():
        parser.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    options = vars(parser.parse_args())
    fixture = make_fixture(options.pop("out"), **options)
    print(json.dumps({k: str(v) for k, v in asdict(fixture).items() if isinstance(v, Path)}, indent=1))


if __name__ == "__main__":
    main()
