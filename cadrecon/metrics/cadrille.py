"""The ``cadrille`` protocol (cadrille, CAD-Recode, CADEvolve, CADReasoner): IoU and a unit-cube
Chamfer distance, as col14m/cadrille ``evaluate.py`` computes them, for one prediction per shape.

For each shape:

* the prediction is decoded and built like DeepCAD's evaluation does (or strictly, on request:
  :func:`cadrecon.cad.deepcad_decoding.build_prediction`), meshed with cadquery's
  ``tessellate(0.001, 0.1)`` settings (the kernel's fine tessellation) and its vertices merged,
  as cadrille's STL round trip merges them: the fine tessellation comes unwelded (every face
  has its own boundary nodes), so before merging trimesh's ``is_volume`` is False and no
  volume or boolean can be computed. Fewer than 3 triangles is no mesh (cadrille's
  ``len(mesh.faces) > 2``);
* the mesh is moved into the unit cube: centred on its bounding box, scaled by 1 / its largest
  extent (unless that is below 1e-7), shifted by 0.5. GT meshes are expected normalised the
  same way (cadrille ships its test meshes so); a GT given as a program is normalised here;
* ``chamfer``: 8192 points on each surface (``trimesh.sample.sample_surface``), the means of the
  squared nearest-neighbour distances both ways, summed. Unscaled: tables show it x10^3.
  Unlike cadrille, both draws are seeded (from the run's seed and the id), so runs repeat;
* ``iou``: cadrille's ``compute_iou``: the intersection volume summed over every pair of
  watertight parts, divided by the sum of the part volumes minus it. trimesh's ``split()``
  first fills small holes (a missing triangle or planar side, ``repair=True``) and then leaves
  out every part that is still open, so a mesh whose parts all stay open has volume 0 (IoU 0
  against a closed GT). Where the boolean fails (a watertight part that is not a volume, e.g.
  wound inside out, or one that manifold3d rejects) or the union is empty, cadrille's
  ``compute_iou`` returns None: the shape has no IoU (``iou_reason`` says why) and counts in
  ``iou_invalid_ratio``, while its Chamfer distance stands. Self-intersection is not checked,
  as in cadrille: parts that overlap each other are each intersected with the GT, so their
  overlap counts twice (two overlapping unit cubes shifted by 0.5 score IoU 1.0 against one of
  them, not 0.67); the kernel's fuse makes such predictions rare.

A shape is invalid (for both numbers) when its prediction does not build or mesh, when its
GT mesh is missing or not a mesh (the reason says which file), or when the build times out.
``invalid_ratio`` is cadrille's IR (shapes without a Chamfer distance / n).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cadrecon.cad.errors import CadError

N_POINTS_CADRILLE = 8192
_MIN_EXTENT = 1e-7  # cadrille leaves a mesh this small unscaled

# A GT is a mesh file (``<id>.stl``) or a GT program (an (N, 17) vector) to build.
GroundTruth = str | np.ndarray


class GroundTruthError(ValueError):
    """A GT mesh file that is missing or cannot be read as a triangle mesh."""


@dataclass(frozen=True)
class CadrilleScore:
    """One shape's outcome: ``chamfer`` None when invalid (``reason``), ``iou`` None when the
    shape is invalid or its IoU could not be computed (``iou_reason``)."""

    id: str
    chamfer: float | None
    iou: float | None
    reason: str | None = None
    iou_reason: str | None = None

    @property
    def invalid(self) -> bool:
        return self.chamfer is None


def to_unit_cube(mesh):
    """A copy of ``mesh`` centred on its bounding box, scaled by its largest extent, at +0.5."""
    mesh = mesh.copy()
    mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2.0)
    extent = float(np.max(mesh.extents))
    if extent > _MIN_EXTENT:
        mesh.apply_scale(1.0 / extent)
    mesh.apply_translation([0.5, 0.5, 0.5])
    return mesh


def program_volume_mesh(vec, strict: bool = False):
    """A program -> its fine mesh with merged vertices, in the unit cube; CadError if it does
    not build, or has fewer than 3 triangles."""
    from cadrecon.cad.deepcad_decoding import build_prediction
    from cadrecon.cad.kernel import EmptyShapeError
    from cadrecon.cad.mesh import FINE_TESSELLATION, tessellate

    mesh = tessellate(build_prediction(vec, strict).shape, FINE_TESSELLATION)
    mesh.merge_vertices()
    if len(mesh.faces) <= 2:
        raise EmptyShapeError(f"mesh has {len(mesh.faces)} triangles (cadrille needs more than 2)")
    return to_unit_cube(mesh)


def load_gt_mesh(path: str | Path):
    """A GT mesh file as one Trimesh (as cadrille's ``trimesh.load_mesh``); GroundTruthError
    naming the file when it is missing, unreadable or holds no triangles."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise GroundTruthError(f"GT mesh {path} does not exist")
    try:
        mesh = trimesh.load_mesh(str(path))
    except Exception as exc:  # noqa: BLE001 - trimesh's loaders raise many unrelated types
        raise GroundTruthError(f"GT mesh {path} is not a mesh: {type(exc).__name__}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GroundTruthError(f"GT mesh {path} is not a mesh (no triangles)")
    return mesh


def chamfer_8192(gt_mesh, pred_mesh, n_points: int, seed: int) -> float:
    """cadrille's ``compute_chamfer_distance`` with seeded draws (GT seed, prediction seed + 1)."""
    import trimesh
    from scipy.spatial import cKDTree

    gt_points, _ = trimesh.sample.sample_surface(gt_mesh, n_points, seed=seed)
    pred_points, _ = trimesh.sample.sample_surface(pred_mesh, n_points, seed=seed + 1)
    to_gt, _ = cKDTree(gt_points).query(pred_points, k=1)
    to_pred, _ = cKDTree(pred_points).query(gt_points, k=1)
    return float(np.mean(np.square(to_gt)) + np.mean(np.square(to_pred)))


def volumetric_iou(gt_mesh, pred_mesh) -> tuple[float | None, str | None]:
    """cadrille's ``compute_iou`` -> (IoU, None), or (None, why) where it returns None."""
    try:
        gt_parts, pred_parts = gt_mesh.split(), pred_mesh.split()
        intersection = 0.0
        for gt_part in gt_parts:
            for pred_part in pred_parts:
                common = gt_part.intersection(pred_part)
                intersection += common.volume if common is not None else 0.0
        union = sum(m.volume for m in gt_parts) + sum(m.volume for m in pred_parts) - intersection
    # cadrille's bare ``except``: any failure of the boolean makes the IoU undefined; the reason
    # is kept so that it can be seen
    except Exception as exc:  # noqa: BLE001
        return None, f"boolean failed: {type(exc).__name__}: {exc}"
    if not np.isfinite(intersection):
        return None, f"the boolean gave a non-finite intersection volume ({intersection})"
    if not union > 0:
        return None, "empty union (no watertight part on either side)"
    iou = float(intersection / union)
    if iou < 0:
        # an empty intersection comes back as round-off (measured: -6.9e-13); a clearly negative
        # volume is an inside-out part, for which the IoU means nothing
        if iou > -1e-9:
            return 0.0, None
        return None, f"negative intersection volume {intersection:.3g} (an inside-out part)"
    return iou, None


def shape_seed(seed: int, shape_id: str) -> int:
    """The seed of one shape's draws: a function of the run's seed and the id only."""
    return zlib.crc32(f"cadrille:{seed}:{shape_id}".encode())


@dataclass(frozen=True)
class CadrilleJob:
    """One shape of the protocol, picklable for the kernel's worker pool. Called with
    ``(id, predicted vec, GT)``; returns a :class:`CadrilleScore`."""

    n_points: int = N_POINTS_CADRILLE
    seed: int = 0
    strict: bool = False

    def __call__(self, task: tuple[str, np.ndarray, GroundTruth]) -> CadrilleScore:
        shape_id, vec, gt = task
        try:
            gt_mesh = load_gt_mesh(gt) if isinstance(gt, str) else program_volume_mesh(gt, strict=True)
        except (GroundTruthError, CadError) as error:
            return CadrilleScore(shape_id, None, None, f"GT: {error}")
        try:
            pred_mesh = program_volume_mesh(vec, self.strict)
        except CadError as error:
            return CadrilleScore(shape_id, None, None, f"prediction: {error}")
        chamfer = chamfer_8192(gt_mesh, pred_mesh, self.n_points, shape_seed(self.seed, shape_id))
        iou, iou_reason = volumetric_iou(gt_mesh, pred_mesh)
        return CadrilleScore(shape_id, chamfer, iou, None, iou_reason)


def score_cadrille(ids: Sequence[str], vectors: Sequence[np.ndarray], ground_truths: Sequence[GroundTruth], *,
                   n_points: int = N_POINTS_CADRILLE, seed: int = 0, workers: int = 2, timeout_s: float = 60.0,
                   pool=None, progress: Callable[[Iterable], Iterable] | None = None,
                   strict: bool = False) -> list[CadrilleScore]:
    """One :class:`CadrilleScore` per shape, in input order.

    ids: (B,) names. vectors: B predicted (N_i, 17) programs. ground_truths: B GT mesh paths
    (str) or GT programs. pool / workers / timeout_s / progress as
    :func:`cadrecon.metrics.reconstruction.score_reconstructions`.
    """
    from cadrecon.cad.pool import WorkerPool

    if not len(ids) == len(vectors) == len(ground_truths):
        raise ValueError(f"ids, vectors and ground_truths differ in length: "
                         f"{len(ids)}, {len(vectors)}, {len(ground_truths)}")
    tasks = [(shape_id, np.asarray(vec), gt if isinstance(gt, str) else np.asarray(gt))
             for shape_id, vec, gt in zip(ids, vectors, ground_truths)]
    scores: list[CadrilleScore | None] = [None] * len(tasks)
    own_pool = pool is None
    pool = WorkerPool(workers=workers, timeout_s=timeout_s) if own_pool else pool
    try:
        finished = pool.imap_unordered(CadrilleJob(n_points=n_points, seed=seed, strict=strict), tasks)
        for result in (progress(finished) if progress is not None else finished):
            shape_id = ids[result.index]
            scores[result.index] = (result.value if result.ok else
                                    CadrilleScore(shape_id, None, None, f"{result.status}: {result.reason}"))
    finally:
        if own_pool:
            pool.close()
    return scores  # type: ignore[return-value]  # every slot is filled above
