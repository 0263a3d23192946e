"""Dense depth head of geometric pretraining: patch tokens -> per-pixel depth and confidence.

    layers [(B, S, P, C_in)] ─► patch tokens, LayerNorm + Linear per layer, summed ─► (B*S, F, h, w)
        ─► two 3x3 convolutions (context across neighbouring patches)
        ─► 1x1 conv to 2 p^2 channels ─► pixel shuffle (each patch paints its p x p pixels)
        ─► depth = exp(x0), confidence = 1 + exp(x1)  (B, S, H, W) each

VGGT's own depth head is a DPT (32.7M parameters at 1B scale, four layers fused at four
resolutions); this one keeps its interface (several backbone layers in, depth plus VGGT's
"expp1" confidence out) at the cost of a linear pixel-shuffle decoder (DUSt3R's "linear" head),
which is what a 64-wide backbone of a few MB can afford. Its weights are saved under
``depth_head.`` beside ``aggregator.`` so a pretrained prior has the official layout's prefixes;
its keys are not VGGT's DPT keys (nothing loads them but this head).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn


class DepthHead(nn.Module):
    """Args:
        in_dim: channels of each backbone layer (the backbone's ``output_dim``).
        patch_size: pixels per patch side (the backbone's).
        layers: which entries of the backbone's output list are fused (negative from the end).
        features: channels of the fused patch map.
    """

    def __init__(self, in_dim: int, patch_size: int, layers: Sequence[int] = (-1,), features: int = 64) -> None:
        super().__init__()
        if not layers:
            raise ValueError("the depth head needs at least one backbone layer")
        self.layers = tuple(int(layer) for layer in layers)
        self.patch_size = patch_size
        self.norms = nn.ModuleList(nn.LayerNorm(in_dim) for _ in self.layers)
        self.projects = nn.ModuleList(nn.Linear(in_dim, features) for _ in self.layers)
        self.refine = nn.Sequential(nn.Conv2d(features, features, 3, padding=1), nn.GELU(),
                                    nn.Conv2d(features, features, 3, padding=1), nn.GELU())
        self.to_pixels = nn.Conv2d(features, 2 * patch_size * patch_size, 1)

    def forward(self, layers: Sequence[Tensor], patch_start_idx: int, grid_hw: tuple[int, int]
                ) -> tuple[Tensor, Tensor]:
        """layers: the backbone's outputs [(B, S, P, in_dim)]; grid_hw: the patch grid (h, w).

        Returns depth (B, S, H, W) > 0 and confidence (B, S, H, W) > 1, H = h p, W = w p.
        """
        batch, frames = layers[0].shape[:2]
        grid_h, grid_w = grid_hw
        fused = 0
        for index, norm, project in zip(self.layers, self.norms, self.projects):
            patches = layers[index][:, :, patch_start_idx:].float()  # (B, S, h*w, in_dim)
            fused = fused + project(norm(patches))  # (B, S, h*w, F)
        fused = fused.reshape(batch * frames, grid_h, grid_w, -1).permute(0, 3, 1, 2)  # (B*S, F, h, w)
        pixels = F.pixel_shuffle(self.to_pixels(self.refine(fused)), self.patch_size)  # (B*S, 2, H, W)
        pixels = pixels.unflatten(0, (batch, frames))  # (B, S, 2, H, W)
        # exp keeps depth positive; 1 + exp is VGGT's confidence activation ("expp1"). The clamp
        # only guards exp's overflow on a diverging step (|x| < 20 is e^20, far past any depth).
        depth = pixels[:, :, 0].clamp(-20, 20).exp()
        confidence = 1 + pixels[:, :, 1].clamp(-20, 20).exp()
        return depth, confidence
