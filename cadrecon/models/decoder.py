"""Non-autoregressive sequence decoder (paper §III-C, "Sequence Decoder"): latent z -> logits of a
whole program at once.

N_c = MAX_TOTAL_LEN learnable query embeddings E (H^(0) = E) go through L pre-norm layers of
H = FFN(CrossAttn(SelfAttn(H), z)); z is projected to ``memory_tokens`` tokens of width d_model for
the cross-attention. Given a token set instead of z (the ``tokens`` aggregator: views kept
spatial), the queries cross-attend to the tokens, each projected to d_model, with the
aggregator's per-token attention bias (its view weights, -inf on padded views). Two linear
heads read H^(L): commands (6 classes per position) and arguments (16 x 256 classes per position).

Arguments use the 256 quantization codes directly, without DeepCAD's +1 shift that makes PAD
(-1) a 257th class: which arguments exist is fixed by the command (``CMD_ARGS_MASK``), so the loss
masks unused ones out (paper's validity mask) and decoding writes -1 there
(``cadrecon.cad.constrained``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from cadrecon.cad.constants import ARGS_DIM, MAX_TOTAL_LEN, N_ARGS, N_COMMANDS


class ProgramLogits(NamedTuple):
    command_logits: Tensor  # (B, N_c, 6)
    args_logits: Tensor  # (B, N_c, 16, 256)


class SequenceDecoder(nn.Module):
    """z (B, latent_dim) -> :class:`ProgramLogits`. Defaults are DeepCAD's decoder sizes."""

    def __init__(self, latent_dim: int = 256, d_model: int = 256, num_layers: int = 4, num_heads: int = 8,
                 dim_feedforward: int = 512, dropout: float = 0.1, num_queries: int = MAX_TOTAL_LEN,
                 memory_tokens: int = 1) -> None:
        super().__init__()
        self.d_model = d_model
        self.num_heads = num_heads
        self.memory_tokens = memory_tokens
        self.queries = nn.Parameter(torch.empty(num_queries, d_model).normal_(std=0.02))
        self.latent_to_memory = nn.Linear(latent_dim, memory_tokens * d_model)
        layer = nn.TransformerDecoderLayer(
            d_model, num_heads, dim_feedforward, dropout, activation="gelu", batch_first=True, norm_first=True)
        self.layers = nn.TransformerDecoder(layer, num_layers, norm=nn.LayerNorm(d_model))
        self.command_head = nn.Linear(d_model, N_COMMANDS)
        self.args_head = nn.Linear(d_model, N_ARGS * ARGS_DIM)

    def forward(self, latent: Tensor | None = None, tokens: Tensor | None = None,
                token_bias: Tensor | None = None) -> ProgramLogits:
        """latent (B, latent_dim), or tokens (B, M, latent_dim) with token_bias (B, M) -> logits."""
        if (latent is None) == (tokens is None):
            raise ValueError("the decoder reads either a latent vector or a token set, exactly one of them")
        if tokens is not None:
            if self.memory_tokens != 1:
                raise ValueError(f"memory_tokens={self.memory_tokens} turns one latent vector into tokens; "
                                 "a token set is read as it is (memory_tokens 1)")
            batch = tokens.shape[0]
            memory = self.latent_to_memory(tokens)  # (B, M, d)
            mask = None
            if token_bias is not None:  # (B * heads, N_c, M): the same additive bias for every query and head
                mask = token_bias[:, None, :].expand(-1, self.queries.shape[0], -1)
                mask = mask.repeat_interleave(self.num_heads, dim=0).to(memory.dtype)
        else:
            batch = latent.shape[0]
            memory = self.latent_to_memory(latent).view(batch, self.memory_tokens, self.d_model)  # (B, M, d)
            mask = None
        queries = self.queries.expand(batch, -1, -1)  # (B, N_c, d)
        hidden = self.layers(queries, memory, memory_mask=mask)  # (B, N_c, d)
        args = self.args_head(hidden).unflatten(-1, (N_ARGS, ARGS_DIM))  # (B, N_c, 16, 256)
        return ProgramLogits(self.command_head(hidden), args)
