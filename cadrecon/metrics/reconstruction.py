"""Per-shape Chamfer distance of predicted programs, by DeepCAD's ``evaluate_ae_cd.py``.

For each shape: the predicted vector is built into a solid in the kernel's worker pool (a
program that fails, hangs or crashes OCCT costs that shape only), 2000 points are sampled on the
protocol tessellation, divided by their max |coord| only when that exceeds 2; the GT cloud
(8096 stored points) is subsampled to 2000; the distance is DeepCAD's (squared nearest-neighbour
distances, the two directional means summed).

Unlike DeepCAD, both draws are seeded, so a run is repeatable: the prediction's sampling uses
``seed``, the GT subsample a seed derived from ``seed`` and the shape id (independent of the
order and the worker that handled the shape).

A shape is invalid when its GT cloud is missing (as DeepCAD counts it), when the vector does not
decode or build ("create_CAD failed"), or when the shape has no surface to sample ("convert pc
failed"), or when its build hangs past the timeout or crashes the worker. Decoding is DeepCAD's
own (:mod:`cadrecon.cad.deepcad_decoding`), so these decisions are those of DeepCAD's script
for any vector; ``strict=True`` uses the strict decoder instead, which rejects out-of-range
codes and malformed structure that DeepCAD builds. As in DeepCAD there is no validity check on
the solid itself: a shape that builds into several solids is sampled as it is.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from cadrecon.cad.constants import N_POINTS_EVAL
from cadrecon.cad.errors import CadError

# DeepCAD's two invalid outcomes, as evaluate_ae_cd.py prints them
CREATE_FAILED, CONVERT_FAILED = "create_CAD failed", "convert pc failed"


@dataclass(frozen=True)
class ShapeScore:
    """The outcome for one shape: a Chamfer distance, or the reason it is invalid."""

    id: str
    chamfer: float | None
    reason: str | None = None

    @property
    def invalid(self) -> bool:
        return self.chamfer is None


@dataclass(frozen=True)
class DeepcadJob:
    """Build one predicted vector and sample it as ``evaluate_ae_cd.py``'s ``process_one``,
    picklable for the kernel's worker pool. Called with ``(name, vec)``; returns
    ``(CREATE_FAILED | CONVERT_FAILED, reason)`` or ``(None, points (n_points, 3))``."""

    n_points: int = N_POINTS_EVAL
    seed: int = 0
    strict: bool = False

    def __call__(self, task):
        from cadrecon.cad.deepcad_decoding import build_prediction
        from cadrecon.cad.mesh import sample_surface

        _, vec = task
        try:
            built = build_prediction(vec, self.strict)
        except CadError as error:
            return CREATE_FAILED, str(error)
        try:
            return None, sample_surface(built.shape, self.n_points, self.seed)
        except CadError as error:
            return CONVERT_FAILED, str(error)


def gt_subsample_seed(seed: int, shape_id: str) -> int:
    """The seed of one shape's GT subsample: a function of the run's seed and the id only."""
    return zlib.crc32(f"{seed}:{shape_id}".encode())


def score_reconstructions(
    ids: Sequence[str],
    vectors: Sequence[np.ndarray],
    gt_points: Sequence[np.ndarray | None],
    *,
    n_points: int = N_POINTS_EVAL,
    seed: int = 0,
    workers: int = 2,
    timeout_s: float = 60.0,
    pool=None,
    progress: Callable[[Iterable], Iterable] | None = None,
    strict: bool = False,
) -> list[ShapeScore]:
    """One ``ShapeScore`` per shape, in input order.

    ids: (B,) names (seed derivation and messages). vectors: B predicted (N_i, 17) programs.
    gt_points: B GT clouds (M_i >= n_points, 3), or None where the GT is missing (invalid).
    pool: a running :class:`cadrecon.cad.pool.WorkerPool` to reuse (e.g. across validation
    batches); otherwise one with ``workers`` processes and ``timeout_s`` per shape is started.
    progress: wraps the stream of finished shapes (e.g. a progress bar).
    strict: decode with the strict decoder instead of DeepCAD's (module docstring).
    """
    from cadrecon.cad.pointcloud import chamfer_distance, normalize_prediction, subsample
    from cadrecon.cad.pool import WorkerPool

    if not len(ids) == len(vectors) == len(gt_points):
        raise ValueError(f"ids, vectors and gt_points differ in length: {len(ids)}, {len(vectors)}, {len(gt_points)}")
    scores: list[ShapeScore | None] = [None] * len(ids)
    tasks, task_shape = [], []
    for index, (shape_id, vec, gt) in enumerate(zip(ids, vectors, gt_points)):
        if gt is None:
            scores[index] = ShapeScore(shape_id, None, "missing GT point cloud")
        else:
            tasks.append((shape_id, np.asarray(vec)))
            task_shape.append(index)

    job = DeepcadJob(n_points=n_points, seed=seed, strict=strict)
    own_pool = pool is None
    pool = WorkerPool(workers=workers, timeout_s=timeout_s) if own_pool else pool
    try:
        finished: Iterator = pool.imap_unordered(job, tasks)
        for result in (progress(finished) if progress is not None else finished):
            index = task_shape[result.index]
            shape_id = ids[index]
            if not result.ok:  # timeout or crash (or a bug: anything but a CadError)
                scores[index] = ShapeScore(shape_id, None, f"{result.status}: {result.reason}")
                continue
            failure, value = result.value
            if failure is not None:
                scores[index] = ShapeScore(shape_id, None, f"{failure}: {value}")
                continue
            predicted = normalize_prediction(value)
            reference = subsample(gt_points[index], n_points, gt_subsample_seed(seed, shape_id))
            scores[index] = ShapeScore(shape_id, chamfer_distance(reference, predicted))
    finally:
        if own_pool:
            pool.close()
    return scores  # type: ignore[return-value]  # every slot is filled above
