"""Patch embedding: non-overlapping p x p patches -> tokens (a strided convolution)."""

from __future__ import annotations

import torch
from torch import nn


class PatchEmbed(nn.Module):
    """``proj`` = Conv2d(in_chans, C, p, stride p); images (N, 3, H, W) -> tokens (N, (H/p)(W/p), C), row-major."""

    def __init__(self, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 1024) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        height, width = images.shape[-2:]
        if height % self.patch_size or width % self.patch_size:
            raise ValueError(
                f"image size {height}x{width} is not a multiple of the patch size {self.patch_size}"
            )
        return self.proj(images).flatten(2).transpose(1, 2)
