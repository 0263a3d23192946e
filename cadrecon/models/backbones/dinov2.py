"""DINOv2 vision transformer as VGGT uses it for patch embedding (state-dict compatible with DINOv2 / VGGT).

Token layout inside the ViT: [cls, registers, patches]. The learned positional embedding covers
cls + a square grid of ``img_size / patch_size`` patches and is added before the registers are
inserted, so registers carry no position. Other image sizes interpolate the patch part of the
embedding (float32, bicubic). The output is the final-normed patch tokens only: cls and register
outputs are discarded, as VGGT does.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from cadrecon.models.backbones.block import Block, run_block
from cadrecon.models.backbones.patch_embed import PatchEmbed

# Width/depth/heads of DINOv2's named ViTs (patch 14). "vitg2" is the giant model of VGGT's name table.
DINOV2_SIZES: dict[str, dict[str, int]] = {
    "vits14": {"embed_dim": 384, "depth": 12, "num_heads": 6},
    "vitb14": {"embed_dim": 768, "depth": 12, "num_heads": 12},
    "vitl14": {"embed_dim": 1024, "depth": 24, "num_heads": 16},
    "vitg2": {"embed_dim": 1536, "depth": 40, "num_heads": 24},
}

# LayerNorm eps of every norm inside the ViT (blocks and the final norm).
DINOV2_NORM_EPS = 1e-6


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT with DINOv2's own arguments; the defaults are ViT-L/14 with 4 registers as VGGT builds it.

    Only the parts VGGT uses are supported: the plain MLP feed-forward (``ffn_layer="mlp"``) and
    unchunked blocks (``block_chunks=0``, keys ``blocks.<i>.*``). ``mask_token`` is DINOv2's
    masked-modelling token: it is never used here and stays frozen, kept so checkpoints load strictly.
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        in_chans: int = 3,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        ffn_bias: bool = True,
        proj_bias: bool = True,
        drop_path_rate: float = 0.0,
        drop_path_uniform: bool = False,
        init_values: float | None = 1.0,
        ffn_layer: str = "mlp",
        block_chunks: int = 0,
        num_register_tokens: int = 4,
        interpolate_antialias: bool = True,
        interpolate_offset: float = 0.0,
        qk_norm: bool = False,
        gradient_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        if ffn_layer != "mlp":
            raise ValueError(f"DINOv2 ffn_layer {ffn_layer!r} is not supported; only 'mlp' (what VGGT uses)")
        if block_chunks != 0:
            raise ValueError(f"DINOv2 block_chunks={block_chunks} is not supported; only 0 (keys blocks.<i>.*)")
        if img_size % patch_size:
            raise ValueError(f"DINOv2 img_size {img_size} is not a multiple of patch_size {patch_size}")
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.num_register_tokens = num_register_tokens
        self.interpolate_antialias = interpolate_antialias
        self.interpolate_offset = interpolate_offset
        self.gradient_checkpointing = gradient_checkpointing

        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, embed_dim))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) if num_register_tokens else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim), requires_grad=False)
        self.patch_embed = PatchEmbed(patch_size, in_chans, embed_dim)
        # Python floats, not torch.linspace(...).item(): the module must build on the meta device.
        rates = [drop_path_rate if drop_path_uniform else drop_path_rate * i / max(depth - 1, 1) for i in range(depth)]
        self.blocks = nn.ModuleList(
            Block(
                embed_dim,
                num_heads,
                mlp_ratio=mlp_ratio,
                qkv_bias=qkv_bias,
                proj_bias=proj_bias,
                ffn_bias=ffn_bias,
                init_values=init_values,
                qk_norm=qk_norm,
                norm_eps=DINOV2_NORM_EPS,
                drop_path=rate,
            )
            for rate in rates
        )
        self.norm = nn.LayerNorm(embed_dim, eps=DINOV2_NORM_EPS)
        self._init_weights()

    def _init_weights(self) -> None:
        """DINOv2's initialisation (timm ViT style); loaded checkpoints overwrite it."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for module in self.blocks.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def position_embedding(self, height: int, width: int) -> torch.Tensor:
        """The positional embedding of cls + the (height/p) x (width/p) patch grid, (1, 1 + h*w, C)."""
        grid_h, grid_w = height // self.patch_size, width // self.patch_size
        stored = self.pos_embed.shape[1] - 1
        if grid_h * grid_w == stored and height == width:
            return self.pos_embed
        side = math.isqrt(stored)
        if side * side != stored:
            raise ValueError(f"pos_embed holds {stored} patch positions, not a square grid")
        pos = self.pos_embed.float()  # interpolate in float32 whatever the parameter dtype
        patch_pos = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)  # (1, C, side, side)
        if self.interpolate_offset:
            # DINOv2's older scheme: a scale factor nudged by the offset instead of the target size.
            offset = self.interpolate_offset
            target = {"scale_factor": ((grid_h + offset) / side, (grid_w + offset) / side)}
        else:
            target = {"size": (grid_h, grid_w)}
        patch_pos = F.interpolate(patch_pos, mode="bicubic", antialias=self.interpolate_antialias, **target)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat([pos[:, :1], patch_pos], dim=1).to(self.pos_embed.dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Normalised images (N, 3, H, W) -> final-normed patch tokens (N, (H/p)(W/p), C)."""
        batch, _, height, width = images.shape
        x = self.patch_embed(images)  # (N, h*w, C)
        x = torch.cat([self.cls_token.expand(batch, -1, -1), x], dim=1)  # (N, 1 + h*w, C)
        x = x + self.position_embedding(height, width).to(x.dtype)
        if self.register_tokens is not None:
            registers = self.register_tokens.expand(batch, -1, -1)
            x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)  # (N, 1 + R + h*w, C)
        checkpointed = self.gradient_checkpointing and self.training
        for block in self.blocks:
            x = run_block(block, x, None, checkpointed)
        # The final norm is per token, so normalising only the patch tokens gives the same values.
        return self.norm(x[:, 1 + self.num_register_tokens :])
