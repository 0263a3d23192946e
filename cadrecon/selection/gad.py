"""Geometry-aware deterministic view selection (GAD, the paper's §III-F).

Greedy subset selection under a budget of ``k`` frames. Round t adds the candidate maximizing

    Delta(i | S) = lambda_c * C(i | S) + lambda_q * Q(i) - lambda_r * R(i | S)

* coverage C = weighted sum of C_axis (angle between optical axes, / pi), C_center (distance
  between camera centres, / the largest distance between any two candidates) and C_azimuth
  (azimuth difference around the object's up axis, / pi), each taken to the *nearest* selected
  frame: what the candidate adds that the set does not see yet;
* quality Q = weighted sum of Q_sharpness (variance of the Laplacian, min-max normalized over the
  candidates), Q_entropy (brightness-histogram entropy / log 256) and Q_foreground (share of
  object pixels: the masks, or the pixels that are not white background);
* redundancy R = weighted sum of the similarities R_axis, R_center, R_azimuth to the *most
  similar* selected frame, with similarity ``max(0, 1 - difference / redundancy_radius)``. It
  only bites on near-duplicates (within the radius); with radius 1 it would be 1 - C and add
  nothing that C does not already say.

Every term lies in [0, 1]. The first frame is the one of best quality. Ties go to the lower
index, so the choice is a pure function of the frames and the weights.

The object is located from the cameras alone: its centre is the point nearest to all optical
axes (least squares), its up axis the mean camera up vector (-y in OpenCV).

Without cameras (a user's video) the three pose terms are replaced by one temporal term, the
index distance to the nearest selected frame / (V - 1), with its redundancy counterpart: the
choice is then quality plus spread over time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cadrecon.selection.base import SELECTION, ViewCandidates, ViewSelectionPolicy, check_budget

COVERAGE_TERMS = ("axis", "center", "azimuth")
QUALITY_TERMS = ("sharpness", "entropy", "foreground")
TEMPORAL_TERM = "temporal"

_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601


def _unit_image(image: np.ndarray, index: int) -> np.ndarray:
    """One (H, W, 3) frame as float32 in [0, 1] (float32 halves the time; the statistics are
    min-max normalized or histogram based, far coarser than its precision)."""
    if np.issubdtype(image.dtype, np.integer):
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    image = image.astype(np.float32)
    if image.min() < 0.0 or image.max() > 1.0:
        raise ValueError(f"frame {index}: float images must lie in [0, 1], "
                         f"got [{image.min():.3g}, {image.max():.3g}]")
    return image


def quality_terms(frames: ViewCandidates, background_tolerance: float = 0.02) -> dict[str, np.ndarray]:
    """Q_sharpness, Q_entropy, Q_foreground of every frame, each (V,) in [0, 1].

    Frames are processed one at a time so a long video never sits in memory as floats.
    Without masks a pixel is background when every channel is within ``background_tolerance``
    of white (the renders' background); on a video with another background this term is close
    to 1 everywhere and stops discriminating, which is harmless.
    """
    sharpness, entropy, foreground = (np.empty(frames.num_views) for _ in range(3))
    for v in range(frames.num_views):
        rgb = _unit_image(frames.images[v], v)  # (H, W, 3)
        gray = rgb @ _LUMA  # (H, W)
        if min(gray.shape) >= 3:
            laplacian = (gray[:-2, 1:-1] + gray[2:, 1:-1] + gray[1:-1, :-2] + gray[1:-1, 2:]
                         - 4.0 * gray[1:-1, 1:-1])  # (H-2, W-2)
            sharpness[v] = laplacian.var(dtype=np.float64)
        else:
            sharpness[v] = 0.0
        counts = np.bincount((gray * 255.0 + 0.5).astype(np.int32).ravel(), minlength=256)
        p = counts[counts > 0] / gray.size
        entropy[v] = float(-(p * np.log(p)).sum() / np.log(256.0))
        if frames.masks is not None:
            foreground[v] = float(np.asarray(frames.masks[v], dtype=bool).mean())
        else:
            darkest = np.minimum(np.minimum(rgb[..., 0], rgb[..., 1]), rgb[..., 2])  # 10x faster than min(axis=2)
            foreground[v] = float((darkest < 1.0 - background_tolerance).mean(dtype=np.float64))
    span = np.ptp(sharpness)
    sharpness = (sharpness - sharpness.min()) / span if span > 0 else np.zeros_like(sharpness)
    return {"sharpness": sharpness, "entropy": np.clip(entropy, 0.0, 1.0), "foreground": foreground}


@dataclass(frozen=True)
class CameraLayout:
    """Where the cameras are relative to the object, from camera-from-world extrinsics."""

    centers: np.ndarray  # (V, 3) camera centres in world
    axes: np.ndarray  # (V, 3) unit optical axes (camera +z) in world
    target: np.ndarray  # (3,) the point nearest to all optical axes
    up: np.ndarray  # (3,) unit up axis
    azimuths: np.ndarray  # (V,) radians around ``up`` through ``target``

    @classmethod
    def from_extrinsics(cls, extrinsics: np.ndarray) -> CameraLayout:
        extrinsics = np.asarray(extrinsics, dtype=np.float64)
        rotations, translations = extrinsics[:, :, :3], extrinsics[:, :, 3]  # (V,3,3), (V,3)
        centers = -np.einsum("vji,vj->vi", rotations, translations)  # -R^T t
        axes = rotations[:, 2, :]  # R^T e_z
        axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)

        # Least-squares point nearest to every optical axis: sum_i (I - a a^T)(p - c_i) = 0.
        projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # (V, 3, 3)
        normal_matrix = projectors.sum(axis=0)
        if np.linalg.cond(normal_matrix) < 1e8:
            target = np.linalg.solve(normal_matrix, np.einsum("vij,vj->i", projectors, centers))
        else:  # parallel axes (a sideways pan): no point is seen by all; use the cameras' mean
            target = centers.mean(axis=0)

        up = -rotations[:, 1, :].mean(axis=0)  # OpenCV y points down
        if np.linalg.norm(up) < 1e-6:  # cameras rolled every way: the centres' plane normal
            up = np.linalg.svd(centers - centers.mean(axis=0))[2][-1]
        up = up / np.linalg.norm(up)

        offsets = centers - target
        radial = offsets - (offsets @ up)[:, None] * up  # (V, 3) projected onto the ground plane
        reference = radial[np.argmax(np.linalg.norm(radial, axis=1))]
        if np.linalg.norm(reference) < 1e-12:  # every camera on the up axis: azimuth undefined
            azimuths = np.zeros(len(centers))
        else:
            e1 = reference / np.linalg.norm(reference)
            e2 = np.cross(up, e1)
            azimuths = np.arctan2(radial @ e2, radial @ e1)
        return cls(centers, axes, target, up, azimuths)

    def differences(self) -> dict[str, np.ndarray]:
        """Pairwise normalized differences, each (V, V) in [0, 1]: axis, center, azimuth."""
        axis = np.arccos(np.clip(self.axes @ self.axes.T, -1.0, 1.0)) / np.pi
        baseline = np.linalg.norm(self.centers[:, None] - self.centers[None], axis=2)
        longest = baseline.max()
        center = baseline / longest if longest > 0 else np.zeros_like(baseline)
        turn = self.azimuths[:, None] - self.azimuths[None]
        azimuth = np.abs(np.angle(np.exp(1j * turn))) / np.pi  # wrapped to [0, pi]
        return {"axis": np.clip(axis, 0, 1), "center": np.clip(center, 0, 1), "azimuth": np.clip(azimuth, 0, 1)}


def temporal_differences(num_views: int) -> np.ndarray:
    """(V, V) index distance / (V - 1): the pose-free stand-in for the coverage terms."""
    index = np.arange(num_views, dtype=np.float64)
    return np.abs(index[:, None] - index[None]) / max(num_views - 1, 1)


def _normalized_weights(name: str, weights: Sequence[float], size: int) -> np.ndarray:
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (size,) or (weights < 0).any() or weights.sum() <= 0:
        raise ValueError(f"{name} must be {size} non-negative numbers, not all zero, got {list(weights)}")
    return weights / weights.sum()


@SELECTION.register("gad")
class GeometryAwareSelection(ViewSelectionPolicy):
    """The paper's GAD policy. Defaults are the paper's setting (lambda_c, lambda_q, lambda_r) =
    (0.50, 0.35, 0.15) with equal sub-weights.

    Args:
        lambda_c: weight of the coverage gain C.
        lambda_q: weight of the image quality Q.
        lambda_r: weight of the redundancy penalty R.
        coverage_weights: sub-weights of C_axis, C_center, C_azimuth (normalized to sum 1).
        quality_weights: sub-weights of Q_sharpness, Q_entropy, Q_foreground (normalized).
        redundancy_weights: sub-weights of R_axis, R_center, R_azimuth (normalized).
        redundancy_radius: normalized difference below which two frames count as redundant.
        background_tolerance: how close to white a pixel is background (without masks).
    """

    def __init__(self, lambda_c: float = 0.50, lambda_q: float = 0.35, lambda_r: float = 0.15,
                 coverage_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
                 quality_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
                 redundancy_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
                 redundancy_radius: float = 0.25, background_tolerance: float = 0.02) -> None:
        for name, value in (("lambda_c", lambda_c), ("lambda_q", lambda_q), ("lambda_r", lambda_r)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0 < redundancy_radius <= 1:
            raise ValueError(f"redundancy_radius must lie in (0, 1], got {redundancy_radius}")
        self.lambda_c, self.lambda_q, self.lambda_r = float(lambda_c), float(lambda_q), float(lambda_r)
        self.coverage_weights = _normalized_weights("coverage_weights", coverage_weights, 3)
        self.quality_weights = _normalized_weights("quality_weights", quality_weights, 3)
        self.redundancy_weights = _normalized_weights("redundancy_weights", redundancy_weights, 3)
        self.redundancy_radius = float(redundancy_radius)
        self.background_tolerance = float(background_tolerance)

    def _evidence(self, frames: ViewCandidates) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Per-frame quality terms (V,) and pairwise differences (V, V) of the coverage terms."""
        quality = quality_terms(frames, self.background_tolerance)
        if frames.has_cameras:
            differences = CameraLayout.from_extrinsics(frames.extrinsics).differences()
        else:
            differences = {TEMPORAL_TERM: temporal_differences(frames.num_views)}
        return quality, differences

    def _terms(self, quality: dict[str, np.ndarray], differences: dict[str, np.ndarray],
               selected: Sequence[int]) -> dict[str, np.ndarray]:
        num_views = len(quality["sharpness"])
        terms = {f"Q_{name}": quality[name] for name in QUALITY_TERMS}
        terms["Q"] = sum(w * quality[name] for w, name in zip(self.quality_weights, QUALITY_TERMS))
        # Pose terms carry their sub-weights; the temporal stand-in is the whole of C (and R).
        coverage_weights = dict(zip(COVERAGE_TERMS, self.coverage_weights))
        redundancy_weights = dict(zip(COVERAGE_TERMS, self.redundancy_weights))
        selected = list(selected)
        for name in differences:
            to_selected = differences[name][:, selected]  # (V, |S|)
            if selected:
                terms[f"C_{name}"] = to_selected.min(axis=1)
                terms[f"R_{name}"] = np.clip(1.0 - to_selected / self.redundancy_radius, 0.0, 1.0).max(axis=1)
            else:
                terms[f"C_{name}"] = terms[f"R_{name}"] = np.zeros(num_views)
        terms["C"] = sum(coverage_weights.get(n, 1.0) * terms[f"C_{n}"] for n in differences)
        terms["R"] = sum(redundancy_weights.get(n, 1.0) * terms[f"R_{n}"] for n in differences)
        terms["score"] = self.lambda_c * terms["C"] + self.lambda_q * terms["Q"] - self.lambda_r * terms["R"]
        return terms

    def terms(self, frames: ViewCandidates, selected: Sequence[int]) -> dict[str, np.ndarray]:
        """Every term of Delta(i | selected) for every candidate i, each (V,): ``C``, ``Q``, ``R``,
        their parts ``C_axis`` ... (or ``C_temporal`` without cameras) and ``score`` = Delta."""
        return self._terms(*self._evidence(frames), selected)

    def greedy_order(self, frames: ViewCandidates, k: int) -> list[int]:
        """The chosen frames in the order the greedy search adds them."""
        k = check_budget(frames, k)
        quality, differences = self._evidence(frames)
        q = self._terms(quality, differences, [])["Q"]
        chosen = [int(np.argmax(q))]  # argmax returns the first maximum: lowest index wins ties
        while len(chosen) < k:
            score = self._terms(quality, differences, chosen)["score"]
            score[chosen] = -np.inf
            chosen.append(int(np.argmax(score)))
        return chosen

    def select(self, frames: ViewCandidates, k: int) -> list[int]:
        return sorted(self.greedy_order(frames, k))
