"""The metrics of one evaluation stage, fed with decoded programs and GT point clouds.

``ProgramMetrics`` bundles ACC_cmd, ACC_param, the per-primitive accuracies and, when
``geometry`` is on, the geometric metrics of each protocol in ``protocols`` (each prediction
built into a solid in the kernel's worker pool, one pool per stage so its start-up is paid
once): ``deepcad``, the Chamfer distance and invalid rate of DeepCAD's ``evaluate_ae_cd.py``
(keys ``cd_mean``, ``cd_trimmed_mean``, ``cd_median``, ``invalid_ratio``), and ``cadrille``,
the IoU and unit-cube Chamfer distance of cadrille's ``evaluate.py`` against the GT program's
own mesh (keys ``cadrille_iou_mean``, ``cadrille_cd_mean``, ``cadrille_cd_median``,
``cadrille_invalid_ratio``, ``cadrille_iou_invalid_ratio``). Every member is a torchmetrics
``Metric``, so values are exact under DDP.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from cadrecon.metrics.accuracy import CommandAccuracy, ParameterAccuracy, PrimitiveAccuracy, pad_programs
from cadrecon.metrics.geometry import ChamferDistance, InvalidRate, VolumetricIoU

PROTOCOLS = ("deepcad", "cadrille")

# keys of the flat result, as the paper's tables and DeepCAD's report name them
PRIMITIVE_KEYS = {"Line": "acc_line", "Arc": "acc_arc", "Circle": "acc_circle", "Ext-Plane": "acc_ext_plane",
                  "Ext-Trans": "acc_ext_trans", "Ext-Extent": "acc_ext_extent"}


class ProgramMetrics(nn.Module):
    """Metrics of predicted programs against GT programs (and GT surface points)."""

    def __init__(self, prefix: str = "", geometry: bool = True, workers: int = 2, timeout_s: float = 30.0,
                 seed: int = 0, protocols: Sequence[str] = ("deepcad",)) -> None:
        super().__init__()
        unknown = [p for p in protocols if p not in PROTOCOLS]
        if unknown or not protocols:
            raise ValueError(f"protocols must be a non-empty subset of {list(PROTOCOLS)}, got {list(protocols)}")
        self.prefix = prefix
        self.geometry = geometry
        self.protocols = tuple(protocols)
        self.workers, self.timeout_s, self.seed = workers, timeout_s, seed
        self.acc_cmd = CommandAccuracy()
        # "omit": a shape without an eligible row (every command wrong) is left out of the mean
        # rather than turning the whole run's ACC_param into NaN, as DeepCAD's script would.
        self.acc_param = ParameterAccuracy(nan_policy="omit")
        self.primitives = PrimitiveAccuracy()
        if geometry and "deepcad" in self.protocols:
            self.chamfer = ChamferDistance()
            self.invalid = InvalidRate()
        if geometry and "cadrille" in self.protocols:
            self.cadrille_chamfer = ChamferDistance()
            self.cadrille_invalid = InvalidRate()
            self.cadrille_iou = VolumetricIoU()
        self._pool = None

    def update(self, programs: Sequence[np.ndarray], target: Tensor, points: Tensor | None = None,
               ids: Sequence[str] | None = None) -> None:
        """programs: B unpadded (N_i, 17) predictions; target (B, L, 17) padded GT; points (B, M, 3)
        GT surface points (the deepcad protocol's GT)."""
        preds = pad_programs(programs).to(target.device)
        target = target.long()
        self.acc_cmd.update(preds, target)
        self.acc_param.update(preds, target)
        self.primitives.update(preds, target)
        if not self.geometry:
            return
        ids = list(ids) if ids is not None else [str(i) for i in range(len(programs))]
        if "deepcad" in self.protocols:
            if points is None:
                raise ValueError("the deepcad protocol needs the GT points of each sample")
            from cadrecon.metrics.reconstruction import score_reconstructions

            scores = score_reconstructions(ids, list(programs), list(points.detach().cpu().numpy()),
                                           seed=self.seed, pool=self.worker_pool())
            self.chamfer.update(torch.tensor([s.chamfer for s in scores if not s.invalid], dtype=torch.float64))
            self.invalid.update(torch.tensor([s.invalid for s in scores]))
        if "cadrille" in self.protocols:
            from cadrecon.cad.constrained import truncate_at_eos
            from cadrecon.metrics.cadrille import score_cadrille

            gt_programs = [truncate_at_eos(row) for row in target.detach().cpu().numpy()]
            scores = score_cadrille(ids, list(programs), gt_programs, seed=self.seed, pool=self.worker_pool())
            self.cadrille_chamfer.update(torch.tensor([s.chamfer for s in scores if not s.invalid],
                                                      dtype=torch.float64))
            self.cadrille_invalid.update(torch.tensor([s.invalid for s in scores]))
            self.cadrille_iou.update(torch.tensor([float("nan") if s.iou is None else s.iou for s in scores],
                                                  dtype=torch.float64))

    def worker_pool(self):
        """The kernel worker pool that builds the predictions, started on first use and shut down
        by :meth:`close` (so a caller that builds the same programs, e.g. to choose among a
        beam's candidates, can share it)."""
        if self._pool is None:
            from cadrecon.cad.pool import WorkerPool

            self._pool = WorkerPool(workers=self.workers, timeout_s=self.timeout_s)
        return self._pool

    def compute_flat(self) -> dict[str, Tensor]:
        """``{prefix + key: scalar}`` with the keys of ``cadrecon eval deepcad``."""
        out = {"acc_cmd": self.acc_cmd.compute(), "acc_param": self.acc_param.compute()}
        # ACC_param averages over the shapes with a right curve/Ext command only: the share of
        # shapes it covers says what it is the accuracy of (a constant program may cover few)
        out["acc_param_shapes"] = self.acc_param.defined_share()
        for name, value in self.primitives.compute().items():
            out[PRIMITIVE_KEYS.get(name, name)] = value
        if self.geometry and "deepcad" in self.protocols:
            chamfer = self.chamfer.compute()
            out.update(cd_mean=chamfer["mean"], cd_trimmed_mean=chamfer["trimmed_mean"],
                       cd_median=chamfer["median"], cd_median_ci_low=chamfer["median_ci_low"],
                       cd_median_ci_high=chamfer["median_ci_high"], invalid_ratio=self.invalid.compute())
        if self.geometry and "cadrille" in self.protocols:
            chamfer, iou = self.cadrille_chamfer.compute(), self.cadrille_iou.compute()
            out.update(cadrille_iou_mean=iou["mean"], cadrille_cd_mean=chamfer["mean"],
                       cadrille_cd_median=chamfer["median"], cadrille_invalid_ratio=self.cadrille_invalid.compute(),
                       cadrille_iou_invalid_ratio=iou["invalid_ratio"])
        return {self.prefix + k: v.double() if torch.is_tensor(v) else torch.tensor(v, dtype=torch.float64)
                for k, v in out.items()}

    def reset(self) -> None:
        for metric in self.children():  # every member is a Metric
            metric.reset()
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN: report a metric that could not be computed as null."""
    return None if value is None or math.isnan(value) else float(value)
