"""From one shard sample to a model batch: view choice, resizing, padding.

A *sample* (one CAD model) is what a shard stores (DESIGN.md §3). A *batch* is a dict of
tensors; views are padded to the largest view count in the batch and ``view_mask`` marks the
real ones:

    images      float32 (B, S, 3, H, W) RGB in [0, 1] (the backbone normalizes itself)
    view_mask   bool    (B, S)
    has_camera  bool    (B, S)   a view whose camera is known (False where padded/withheld)
    intrinsics  float32 (B, S, 3, 3) pixels of the resized image
    extrinsics  float32 (B, S, 3, 4) camera-from-world, normalized model frame
    view_index  int64   (B, S)   frame index in the trajectory, -1 where padded
    cad         int64   (B, MAX_TOTAL_LEN, 17) padded with EOS rows
    cad_length  int64   (B,)     rows up to and including the first EOS
    points      float32 (B, 8096, 3) GT surface samples (the evaluation reference)
    id          list[str]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from cadrecon.cad.deepcad_io import pad_vector


@dataclass
class ModelSample:
    """One decoded shard sample: every frame of the trajectory plus the program."""

    id: str
    images: np.ndarray  # (V, H, W, 3) uint8
    intrinsics: np.ndarray  # (V, 3, 3)
    extrinsics: np.ndarray  # (V, 3, 4)
    cad: np.ndarray  # (N, 17) int, ending with EOS
    points: np.ndarray  # (8096, 3)
    meta: Dict[str, Any]


def resize_views(images: np.ndarray, intrinsics: np.ndarray, size: int | Sequence[int]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(V,H,W,3) uint8 -> (V,3,h,w) float in [0,1], intrinsics rescaled to the new pixels.

    Pixel centres stay consistent: with OpenCV's integer pixel centres, a point at pixel u maps
    to (u + 0.5) * s - 0.5, so fx scales by s and cx by (cx + 0.5) * s - 0.5.
    """
    h, w = (size, size) if isinstance(size, int) else tuple(size)
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)
    src_h, src_w = x.shape[-2:]
    K = torch.from_numpy(np.asarray(intrinsics, dtype=np.float32)).clone()
    if (src_h, src_w) != (h, w):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        sx, sy = w / src_w, h / src_h
        K[:, 0, 0] *= sx
        K[:, 1, 1] *= sy
        K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
        K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return x.clamp_(0.0, 1.0), K


def sample_to_item(sample: ModelSample, views: Sequence[int], image_size: int | Sequence[int],
                   use_cameras: bool = True) -> Dict[str, Any]:
    """Keep ``views`` (frame indices, in the order given) and prepare them for the model."""
    views = list(views)
    images, K = resize_views(sample.images[views], sample.intrinsics[views], image_size)
    cad = pad_vector(np.asarray(sample.cad, dtype=np.int64))  # (MAX_TOTAL_LEN, 17), EOS rows after the end
    return {
        "id": sample.id,
        "images": images,
        "intrinsics": K,
        "extrinsics": torch.from_numpy(np.asarray(sample.extrinsics[views], dtype=np.float32)),
        "has_camera": torch.full((len(views),), use_cameras, dtype=torch.bool),
        "view_index": torch.as_tensor(views, dtype=torch.int64),
        "cad": torch.from_numpy(cad),
        "cad_length": torch.tensor(len(sample.cad), dtype=torch.int64),
        "points": torch.from_numpy(np.asarray(sample.points, dtype=np.float32)),
    }


def collate_items(items: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Stack items, padding the view axis to the largest view count (``view_mask``)."""
    n_views = max(item["images"].shape[0] for item in items)
    batch: Dict[str, Any] = {"id": [item["id"] for item in items]}

    def padded(key: str, fill: float | int | bool | None) -> torch.Tensor:
        """Pad with ``fill``, or with copies of the last real view when ``fill`` is None
        (cameras: keeps every padded pose finite, so no masked-out NaN leaks into a sum)."""
        rows = []
        for item in items:
            x = item[key]
            pad = n_views - x.shape[0]
            if pad:
                filler = x[-1:].expand(pad, *x.shape[1:]) if fill is None else \
                    x.new_full((pad, *x.shape[1:]), fill)
                x = torch.cat([x, filler], dim=0)
            rows.append(x)
        return torch.stack(rows)

    batch["images"] = padded("images", 1.0)  # white, like the renders' background
    batch["intrinsics"] = padded("intrinsics", None)
    batch["extrinsics"] = padded("extrinsics", None)
    batch["has_camera"] = padded("has_camera", False)
    batch["view_index"] = padded("view_index", -1)
    batch["view_mask"] = batch["view_index"] >= 0
    for key in ("cad", "cad_length", "points"):
        batch[key] = torch.stack([item[key] for item in items])
    return batch
