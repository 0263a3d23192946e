"""2D rotary position embedding (RoPE) of VGGT's aggregator blocks.

Each attention head's channels are split in two halves: the first rotates with the patch row y,
the second with the column x. Within a half the rotation is the half-split ("NeoX") style, not
interleaved: channel i pairs with channel i + d/2 of the same half. Frequencies are
``base ** (-2i / d)`` for a half of d channels. Tables are built in float32 and cast to the
tokens' dtype when applied, so bf16 autocast keeps accurate angles.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn


class RopeTables(NamedTuple):
    """cos/sin per token and channel, each (N, head_dim) float32; broadcast over batch and heads."""

    cos: torch.Tensor
    sin: torch.Tensor

    def repeat(self, times: int) -> RopeTables:
        """The tables of ``times`` sequences laid end to end (global attention over S frames)."""
        return RopeTables(self.cos.repeat(times, 1), self.sin.repeat(times, 1))


def grid_positions(height: int, width: int, num_special: int, device: torch.device | None = None) -> torch.Tensor:
    """(y, x) of one frame's tokens, (num_special + height*width, 2) float32.

    Special tokens (camera, registers) sit at (0, 0), where the rotation is the identity; patch
    (row r, column c) in row-major order sits at (r + 1, c + 1).
    """
    rows = torch.arange(1, height + 1, device=device, dtype=torch.float32)
    cols = torch.arange(1, width + 1, device=device, dtype=torch.float32)
    patches = torch.cartesian_prod(rows, cols).reshape(height * width, 2)
    special = torch.zeros(num_special, 2, device=device, dtype=torch.float32)
    return torch.cat([special, patches], dim=0)


class RotaryPositionEmbedding2D(nn.Module):
    """Builds RoPE tables for token positions; parameter-free, shared by all blocks."""

    def __init__(self, frequency: float = 100.0) -> None:
        super().__init__()
        if frequency <= 0:
            raise ValueError(f"RoPE frequency must be positive, got {frequency}")
        self.frequency = float(frequency)

    def forward(self, positions: torch.Tensor, head_dim: int) -> RopeTables:
        """``positions`` (N, 2) as (y, x) -> tables (N, head_dim)."""
        if head_dim % 4:
            raise ValueError(f"2D RoPE needs a head dimension divisible by 4, got {head_dim}")
        half = head_dim // 2
        exponents = torch.arange(0, half, 2, device=positions.device, dtype=torch.float32) / half
        inv_freq = 1.0 / (self.frequency**exponents)  # (half/2,)
        angles = positions.float()[:, :, None] * inv_freq  # (N, 2, half/2): y then x
        angles = torch.cat([angles, angles], dim=-1).flatten(1)  # (N, head_dim): [y | y | x | x]
        return RopeTables(angles.cos(), angles.sin())

    def extra_repr(self) -> str:
        return f"frequency={self.frequency:g}"


def apply_rope(tokens: torch.Tensor, tables: RopeTables) -> torch.Tensor:
    """Rotate ``tokens`` (..., N, head_dim) by ``tables`` (N, head_dim)."""
    halves = tokens.unflatten(-1, (2, 2, -1))  # (..., N, axis, half of the axis, head_dim/4)
    first, second = halves.unbind(-2)
    rotated = torch.stack((-second, first), dim=-2).flatten(-3)
    cos, sin = tables.cos.to(tokens.dtype), tables.sin.to(tokens.dtype)
    return tokens * cos + rotated * sin
