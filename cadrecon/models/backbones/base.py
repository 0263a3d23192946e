"""What every backbone provides, and the ``backbone`` registry.

A backbone turns (B, S, 3, H, W) RGB images in [0, 1] into per-layer token sequences
(B, S, P, output_dim) per frame: ``[camera (1), other special tokens, patches (h*w)]``, so the
camera-condition token sits in slot 0 of every frame and the patch tokens start at
``patch_start_idx``. Its constructor takes ``output_layers`` (layer indices, negative from the
end; None returns every layer) because the fine-tuning module reads one layer and pretraining
reads all of them.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor, nn

from cadrecon.registry import Registry


@runtime_checkable
class Backbone(Protocol):
    """What ``models/module.py`` and ``models/pretrain.py`` use of a backbone, besides its being an
    ``nn.Module`` (fine-tuning wraps its linear layers, checkpoints load into its state dict)."""

    embed_dim: int  # C: the width of the camera slot (and of the camera-condition tokens)
    output_dim: int  # channels of each returned layer (2C for VGGT: frame and global halves)
    patch_start_idx: int  # index of the first patch token of a frame
    patch_size: int  # pixels per patch side
    # The learned token of the camera slot, used when forward gets no camera_tokens; the module
    # freezes it when its own camera tokens take the slot.
    camera_token: nn.Parameter

    def patch_grid(self, height: int, width: int) -> tuple[int, int]:
        """Patch rows and columns (h, w) of a ``height`` x ``width`` input; raises for a size
        that is not a multiple of ``patch_size``."""
        ...

    def forward(self, images: Tensor, camera_tokens: Tensor | None = None) -> tuple[list[Tensor], int]:
        """images (B, S, 3, H, W) in [0, 1], camera_tokens (B, S, embed_dim) or None ->
        (the requested layers, each (B, S, P, output_dim), patch_start_idx)."""
        ...


BACKBONES: Registry[Backbone] = Registry("backbone")
