"""Predictions as DeepCAD result folders, the format ``eval deepcad``, ``eval cadrille`` and
DeepCAD's own ``evaluation/*.py`` read: one ``<id>_vec.h5`` per shape with int64 ``out_vec`` and
``gt_vec``, both cut to the GT's length (before its EOS), as DeepCAD's ``test.py`` writes them.

Add the callback to ``predict`` (or ``test``) on request::

    cadrecon predict -c CONFIG --ckpt_path CKPT \\
        --trainer.callbacks+=cadrecon.eval.prediction_writer.DeepCADResultWriter \\
        --trainer.callbacks.output_dir=results/test

Every rank writes the shapes of its own batches (one file per shape), so DDP needs no gathering.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

from cadrecon.cad.constants import EOS_VEC, MAX_TOTAL_LEN


def padded_prediction(program: np.ndarray, length: int = MAX_TOTAL_LEN) -> np.ndarray:
    """An unpadded (N, 17) prediction with EOS rows up to ``length``: DeepCAD's ``test.py`` cuts
    the model's full-length output at the GT length, so a prediction that ends early must still
    have that many rows (EOS, which every protocol reads as the end)."""
    program = np.asarray(program, dtype=np.int64)
    if len(program) >= length:
        return program
    return np.concatenate([program, np.repeat(EOS_VEC[None].astype(np.int64), length - len(program), axis=0)])


class DeepCADResultWriter(BasePredictionWriter):
    """Write ``output_dir/<id>_vec.h5`` for every predicted shape of ``predict`` and ``test``.

    Needs a step output with ``id`` (B names) and ``programs`` (B unpadded (N_i, 17) arrays),
    and the batch's padded GT programs ``cad`` (B, L, 17).
    """

    def __init__(self, output_dir: str) -> None:
        super().__init__(write_interval="batch")
        self.output_dir = Path(output_dir)

    def write_on_batch_end(self, trainer, pl_module, prediction: Mapping[str, Any],
                           batch_indices: Sequence[int] | None, batch: Mapping[str, Any], batch_idx: int,
                           dataloader_idx: int = 0) -> None:
        from cadrecon.cad.deepcad_io import write_result

        if "cad" not in batch:
            raise ValueError("DeepCADResultWriter needs the GT programs ('cad') in each batch")
        gts = batch["cad"].detach().cpu().numpy()
        for shape_id, program, gt in zip(prediction["id"], prediction["programs"], gts):
            write_result(self.output_dir, shape_id, padded_prediction(program, max(MAX_TOTAL_LEN, len(gt))), gt)

    def on_test_batch_end(self, trainer, pl_module, outputs: Mapping[str, Any], batch: Mapping[str, Any],
                          batch_idx: int, dataloader_idx: int = 0) -> None:
        self.write_on_batch_end(trainer, pl_module, outputs, None, batch, batch_idx, dataloader_idx)
