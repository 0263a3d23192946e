"""A report's gallery: a run's predictions for the first test samples, rendered beside the GT.

Each item shows the views the model was given (chosen by the run's selection policy) with the
weight the aggregator gave each, and the predicted and the ground-truth solids rendered from the
first view's camera, so a misplaced or mis-sized solid is visible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

from cadrecon.eval.report import GalleryItem

THUMBNAIL = 224  # px: the report shows thumbnails; full-size 518 px PNGs would bloat its HTML


def _thumbnail(image: np.ndarray) -> np.ndarray:
    from PIL import Image

    picture = Image.fromarray(np.asarray(image, dtype=np.uint8))
    if max(picture.size) > THUMBNAIL:
        picture.thumbnail((THUMBNAIL, THUMBNAIL), Image.Resampling.LANCZOS)
    return np.asarray(picture)


def gallery_items(batch: Dict[str, Any], programs: Sequence[np.ndarray], view_weights) -> List[GalleryItem]:
    """Gallery items of one model batch (:mod:`cadrecon.data.batch`) and its decoded programs."""
    from cadrecon.eval.visualize import render_program

    items = []
    for b, sample_id in enumerate(batch["id"]):
        valid = batch["view_mask"][b].nonzero().flatten().tolist()
        views = [(batch["images"][b, s].permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)
                 for s in valid]  # (H, W, 3) each
        captions = [f"frame {int(batch['view_index'][b, s])}, w={float(view_weights[b, s]):.2f}" for s in valid]
        camera = (batch["intrinsics"][b, valid[0]].numpy(), batch["extrinsics"][b, valid[0]].numpy())
        size = tuple(batch["images"].shape[-2:])
        gt = batch["cad"][b, : int(batch["cad_length"][b])].numpy()
        prediction = render_program(programs[b], *camera, size)
        ground_truth = render_program(gt, *camera, size)
        weights = ", ".join(f"{float(view_weights[b, s]):.2f}" for s in valid)
        items.append(GalleryItem(
            title=str(sample_id),
            views=[_thumbnail(v) for v in views],
            view_captions=captions,
            prediction=None if prediction is None else _thumbnail(prediction),
            ground_truth=None if ground_truth is None else _thumbnail(ground_truth),
            caption=f"{len(programs[b])} predicted rows vs {len(gt)} in the GT program; "
                    f"aggregator view weights {weights}"))
    return items


def predict_gallery(config: str | Path, checkpoint: str | Path, n_items: int) -> List[GalleryItem]:
    """Predict the first ``n_items`` test samples of a run (its resolved ``config`` and its
    ``checkpoint``) on one device of this machine and render them."""
    import torch
    from lightning.pytorch import Callback

    from cadrecon.train import run_lightning_cli

    class KeepBatches(Callback):
        def __init__(self) -> None:
            self.batches: List[tuple[Dict[str, Any], Dict[str, Any]]] = []

        def on_predict_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
            cpu = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            self.batches.append((cpu, outputs))

    on_gpu = torch.cuda.is_available()
    overrides = [
        "--trainer.devices=1", "--trainer.num_nodes=1", "--trainer.strategy=auto", "--trainer.logger=false",
        f"--trainer.accelerator={'gpu' if on_gpu else 'cpu'}", "--trainer.enable_progress_bar=false",
        "--trainer.limit_predict_batches=1", f"--data.batch_size={n_items}", "--data.num_workers=0",
        # every weight comes from the checkpoint: never fetch the pretrained backbone for this
        "--model.backbone_checkpoint=null",
    ]
    if not on_gpu:
        overrides.append("--trainer.precision=32-true")  # CPUs run mixed-precision configs slowly or not at all
    cli = run_lightning_cli(["-c", str(config), *overrides], run=False)
    keep = KeepBatches()
    cli.trainer.callbacks.append(keep)
    cli.trainer.predict(cli.model, datamodule=cli.datamodule, ckpt_path=str(checkpoint), return_predictions=False)
    items: List[GalleryItem] = []
    for batch, outputs in keep.batches:
        items += gallery_items(batch, outputs["programs"], outputs["view_weights"])
    return items[:n_items]
