"""Multi-head self-attention with optional per-head q/k LayerNorm and 2D RoPE (VGGT / DINOv2 layout)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cadrecon.models.backbones.rope import RopeTables, apply_rope


class Attention(nn.Module):
    """``qkv`` Linear(C, 3C) laid out [q | k | v], each head-major; SDPA; ``proj`` Linear(C, C).

    With ``qk_norm`` a LayerNorm over the head dimension (eps 1e-5, affine) normalises q and k
    before RoPE, as in VGGT's aggregator blocks; DINOv2's blocks have neither.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embedding dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        """x (B, N, C), rope tables (N, head_dim) or None -> (B, N, C)."""
        batch, length, dim = x.shape
        qkv = self.qkv(x).view(batch, length, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x (B, heads, N, head_dim)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        # Under autocast the LayerNorms return float32 while v stays in the low precision; SDPA
        # needs one dtype.
        out = F.scaled_dot_product_attention(q.to(v.dtype), k.to(v.dtype), v)  # (B, heads, N, head_dim)
        return self.proj(out.transpose(1, 2).reshape(batch, length, dim))
