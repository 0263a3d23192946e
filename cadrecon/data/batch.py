"""From one shard sample to a model batch: view choice, resizing, padding.

A *sample* (one CAD model) is what a shard stores (docs/formats.md §4). A *batch* is a dict of
tensors; views are padded to the largest view count in the batch and ``view_mask`` marks the
real ones (training batches draw one view count per batch, so they are never padded):

    images      float32 (B, S, 3, H, W) RGB in [0, 1] (the backbone normalizes itself); padded
                views are white, like the renders' background
    view_mask   bool    (B, S)
    has_camera  bool    (B, S)   a view whose camera is given to the model (False where padded,
                                 and everywhere in the no-camera ablation)
    intrinsics  float32 (B, S, 3, 3) pixels of the resized image (OpenCV, integer pixel centres)
    extrinsics  float32 (B, S, 3, 4) camera-from-world, normalized model frame; padded views
                repeat the last real camera, so every pose stays finite
    view_index  int64   (B, S)   frame index in the trajectory, -1 where padded
    cad         int64   (B, MAX_TOTAL_LEN, 17) padded with EOS rows
    cad_length  int64   (B,)     rows up to and including the first EOS
    points      float32 (B, 8096, 3) GT surface samples (the evaluation reference)
    depths      float32 (B, S, H, W) optional: depth along the camera's z axis in the model's
                units, 0 = background (and padded views); only when every sample of the batch
                comes from shards with depth maps (``000.depth.png`` ..., docs/formats.md §4)
    id          list[str]

The GT cameras are always in the batch, also when ``has_camera`` is False, so that the camera
decoder is supervised in the no-camera ablation too.

The DataModule's loaders carry ``images`` as uint8 (B, S, H, W, 3), channels-last as decoded,
and ``ShardDataModule`` turns them into the float32 (B, S, 3, H, W) above in
``on_after_batch_transfer``, i.e. on the device, so a model's step always receives floats.
Shipping uint8 out of the loader workers halves their CPU time (a quarter of the bytes through
shared memory, whose fresh pages cost a page fault each, no float pass, no transpose on the CPU;
measured with ``benchmarks/bench_data.py``) and quarters the host-to-device copy.
Code that iterates those loaders itself applies :func:`images_to_float`;
:func:`collate_items` called directly gives floats.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cadrecon.cad.deepcad_io import pad_vector


@dataclass
class ModelSample:
    """One decoded shard sample: the frames asked for, every camera, the program and GT points.

    ``images`` holds the decoded frames only, ``frames`` says which (trajectory indices,
    ascending); by default every frame, so ``images[v]`` is frame ``v``.
    """

    id: str
    images: np.ndarray  # (len(frames), H, W, 3) uint8
    intrinsics: np.ndarray  # (V, 3, 3), every frame of the trajectory
    extrinsics: np.ndarray  # (V, 3, 4)
    cad: np.ndarray  # (N, 17) int, ending with EOS
    points: np.ndarray  # (8096, 3)
    meta: dict[str, Any]
    frames: list[int] | None = None
    depths: np.ndarray | None = None  # (len(frames), H, W) float32, 0 = background; None without depth maps

    def __post_init__(self) -> None:
        if self.frames is None:
            self.frames = list(range(len(self.images)))
        if len(self.frames) != len(self.images):
            raise ValueError(f"sample {self.id}: {len(self.images)} images for frames {self.frames}")
        if self.depths is not None and self.depths.shape != self.images.shape[:3]:
            raise ValueError(f"sample {self.id}: depth maps {self.depths.shape} for images {self.images.shape}")

    @property
    def num_frames(self) -> int:
        return len(self.intrinsics)


def resize_views(images: np.ndarray, intrinsics: np.ndarray, size: int | Sequence[int]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, H, W, 3) uint8 -> (V, h, w, 3) uint8 and the intrinsics rescaled to the new pixels.

    Resizing is antialiased bilinear, rounded back to 8 bits: images stay uint8 and
    channels-last until :func:`images_to_float`. Pixel centres stay consistent: with OpenCV's
    integer pixel centres, a point at pixel u maps to (u + 0.5) s - 0.5, so fx scales by s and
    cx becomes (cx + 0.5) s - 0.5.
    """
    h, w = (size, size) if isinstance(size, int) else tuple(size)
    x = torch.from_numpy(np.ascontiguousarray(images))  # (V, H, W, 3)
    src_h, src_w = x.shape[1:3]
    K = torch.from_numpy(np.asarray(intrinsics, dtype=np.float32)).clone()
    if (src_h, src_w) != (h, w):
        x = F.interpolate(x.permute(0, 3, 1, 2).float(), size=(h, w), mode="bilinear", align_corners=False,
                          antialias=True)  # (V, 3, h, w)
        x = x.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()  # (V, h, w, 3)
        sx, sy = w / src_w, h / src_h
        K[:, 0, 0] *= sx
        K[:, 1, 1] *= sy
        K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
        K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return x, K


def resize_depths(depths: np.ndarray, size: int | Sequence[int]) -> torch.Tensor:
    """(V, H, W) float32 depth -> (V, h, w) by nearest neighbour on pixel centres (the same
    centres as :func:`resize_views`), so no value is blended across the object's silhouette
    with the background's 0."""
    h, w = (size, size) if isinstance(size, int) else tuple(size)
    x = torch.from_numpy(np.ascontiguousarray(depths, dtype=np.float32))
    if x.shape[1:] != (h, w):
        x = F.interpolate(x[:, None], size=(h, w), mode="nearest-exact")[:, 0]
    return x


def sample_to_item(sample: ModelSample, views: Sequence[int], image_size: int | Sequence[int],
                   use_cameras: bool = True) -> dict[str, Any]:
    """Keep ``views`` (trajectory frame indices, in the order given; each must be decoded) and
    prepare them for the model; images stay uint8 (V, h, w, 3) until :func:`images_to_float`."""
    views = list(views)
    position = {frame: row for row, frame in enumerate(sample.frames)}
    missing = [v for v in views if v not in position]
    if missing:
        raise ValueError(f"sample {sample.id}: frames {missing} were not decoded (have {sample.frames})")
    rows = [position[v] for v in views]
    decoded = sample.images if rows == list(range(len(sample.frames))) else sample.images[rows]  # no copy if all
    images, K = resize_views(decoded, sample.intrinsics[views], image_size)
    item = {
        "id": sample.id,
        "images": images,
        "intrinsics": K,
        "extrinsics": torch.from_numpy(np.asarray(sample.extrinsics[views], dtype=np.float32)),
        "has_camera": torch.full((len(views),), use_cameras, dtype=torch.bool),
        "view_index": torch.as_tensor(views, dtype=torch.int64),
        "cad": torch.from_numpy(pad_vector(np.asarray(sample.cad, dtype=np.int64))),  # EOS rows after the end
        "cad_length": torch.tensor(len(sample.cad), dtype=torch.int64),
        "points": torch.from_numpy(np.asarray(sample.points, dtype=np.float32)),
    }
    if sample.depths is not None:
        item["depths"] = resize_depths(sample.depths[rows], image_size)  # (V, h, w)
    return item


def _batch_tensor(shape: Sequence[int], dtype: torch.dtype) -> torch.Tensor:
    """An empty batch tensor; in a loader worker it is made in shared memory (as torch's
    default_collate does), so that handing it to the main process copies nothing."""
    out = torch.empty(tuple(shape), dtype=dtype)
    return out.share_memory_() if torch.utils.data.get_worker_info() is not None else out


def collate_items(items: list[dict[str, Any]], float_images: bool = True) -> dict[str, Any]:
    """Stack items into a batch (see the module docstring), padding the view axis to the
    largest view count; each tensor is written once into its batch tensor.

    ``float_images=False`` leaves the images as the loaders carry them, uint8 (B, S, H, W, 3)
    channels-last, padded with 255, for :func:`images_to_float` to convert on the device.
    """
    n_views = max(item["images"].shape[0] for item in items)
    batch_size = len(items)

    def padded(key: str, fill: float | int | bool | None) -> torch.Tensor:
        """(B, n_views, ...) of ``key``, padded with ``fill``, or with copies of the last real
        view when ``fill`` is None (cameras: keeps every padded pose finite, so no masked-out
        NaN leaks into a sum)."""
        first = items[0][key]
        out = _batch_tensor((batch_size, n_views, *first.shape[1:]), first.dtype)
        for row, item in enumerate(items):
            x = item[key]
            out[row, :len(x)] = x
            if len(x) < n_views:
                out[row, len(x):] = x[-1] if fill is None else fill
        return out

    def stacked(key: str) -> torch.Tensor:
        first = items[0][key]
        return torch.stack([item[key] for item in items],
                           out=_batch_tensor((batch_size, *first.shape), first.dtype))

    batch: dict[str, Any] = {"id": [item["id"] for item in items]}
    batch["images"] = padded("images", 255)  # (B, S, H, W, 3) uint8, padded white like the renders' background
    batch["intrinsics"] = padded("intrinsics", None)
    batch["extrinsics"] = padded("extrinsics", None)
    batch["has_camera"] = padded("has_camera", False)
    batch["view_index"] = padded("view_index", -1)
    batch["view_mask"] = batch["view_index"] >= 0
    for key in ("cad", "cad_length", "points"):
        batch[key] = stacked(key)
    if all("depths" in item for item in items):
        batch["depths"] = padded("depths", 0.0)  # (B, S, H, W), padded views are background
    return images_to_float(batch) if float_images else batch


def images_to_float(batch: dict[str, Any]) -> dict[str, Any]:
    """The loaders' uint8 (B, S, H, W, 3) images -> the model's float32 (B, S, 3, H, W) in
    [0, 1], where they are (on the GPU when called from ``on_after_batch_transfer``): one copy
    that also moves the channels first. Float images are left as they are."""
    images = batch["images"]
    if images.dtype == torch.uint8:
        B, S, H, W, C = images.shape
        out = torch.empty((B, S, C, H, W), dtype=torch.float32, device=images.device)
        batch["images"] = out.copy_(images.permute(0, 1, 4, 2, 3)).mul_(1.0 / 255.0)
    return batch
