"""Cross-view context aggregators (paper §III-C, "Cross-View Context Aggregator"): per-view patch
feature maps of a variable number of views -> one latent z per sample.

Every aggregator runs the same shared conv encoder over each valid view (Conv2d + BatchNorm2d +
ReLU layers, then adaptive average pooling: v_i in R^{d_v}), pools the views, and projects the
pooled feature to z with one Linear; they differ only in the pooling, so the paper's aggregator
ablation (attention vs mean vs max) changes nothing else:

* ``attention``: alpha = softmax over the valid views of MLP(v_i), f = sum alpha_i v_i;
* ``mean``: f = the mean of the valid v_i; its view weights are uniform;
* ``max``: f = the channel-wise max over the valid v_i; its view weight of a view is the share of
  the d_v channels whose max it holds (so the weights still sum to 1 and show which views win).

Padded views (``view_mask`` False) never enter the conv encoder: the valid views are gathered
first, so they cannot change z, and BatchNorm's batch statistics (and running statistics) come
from valid views only. View weights are 0 on padded views.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from cadrecon.registry import Registry

AGGREGATORS: Registry[nn.Module] = Registry("aggregator")


class Aggregated(NamedTuple):
    latent: Tensor  # (B, d_z)
    view_weights: Tensor  # (B, S), sums to 1 over the valid views, 0 on padded views


class ViewEncoder(nn.Module):
    """Shared conv encoder: one view's feature map (N, C_in, h, w) -> v (N, channels[-1])."""

    def __init__(self, in_channels: int, channels: Sequence[int] = (512, 256), kernel_size: int = 3,
                 stride: int = 2, pooled_grid: int = 1) -> None:
        super().__init__()
        if not channels:
            raise ValueError("the view encoder needs at least one conv layer (channels is empty)")
        if pooled_grid < 1:
            raise ValueError(f"pooled_grid must be >= 1, got {pooled_grid}")
        layers = []
        for c_in, c_out in zip([in_channels, *channels[:-1]], channels):
            layers += [nn.Conv2d(c_in, c_out, kernel_size, stride, padding=kernel_size // 2, bias=False),
                       nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
        # pooled_grid 1 is the paper's global average; g > 1 keeps a g x g layout of the view
        # (where in the image the features are), flattened: d_v = channels[-1] * g^2
        self.layers = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(pooled_grid), nn.Flatten(1))
        self.out_dim = channels[-1] * pooled_grid * pooled_grid

    def forward(self, features: Tensor) -> Tensor:
        return self.layers(features)


class ViewAggregator(nn.Module, ABC):
    """Base of the registered aggregators; subclasses define :meth:`pool`."""

    def __init__(self, in_channels: int = 2048, latent_dim: int = 256, channels: Sequence[int] = (512, 256),
                 kernel_size: int = 3, stride: int = 2, pooled_grid: int = 1) -> None:
        super().__init__()
        self.encoder = ViewEncoder(in_channels, channels, kernel_size, stride, pooled_grid)
        self.project = nn.Linear(self.encoder.out_dim, latent_dim)

    def encode_views(self, features: Tensor, view_mask: Tensor) -> Tensor:
        """(B, S, h, w, C_in) channels-last maps -> (B, S, d_v), zeros on padded views."""
        valid = features[view_mask].permute(0, 3, 1, 2)  # (N_valid, C_in, h, w)
        encoded = self.encoder(valid)  # (N_valid, d_v)
        out = encoded.new_zeros(*view_mask.shape, encoded.shape[-1])
        out[view_mask] = encoded
        return out

    @abstractmethod
    def pool(self, views: Tensor, view_mask: Tensor) -> tuple[Tensor, Tensor]:
        """(B, S, d_v) encoded views -> fused (B, d_v) and view weights (B, S)."""

    def forward(self, features: Tensor, view_mask: Tensor | None = None) -> Aggregated:
        """features (B, S, h, w, C_in), view_mask (B, S) bool (None: all valid) -> :class:`Aggregated`."""
        if features.dim() != 5:
            raise ValueError(f"features must be (B, S, h, w, C), got {tuple(features.shape)}")
        if view_mask is None:
            view_mask = torch.ones(features.shape[:2], dtype=torch.bool, device=features.device)
        if not bool(view_mask.any(1).all()):
            raise ValueError("every sample needs at least one valid view (a row of view_mask is all False)")
        fused, weights = self.pool(self.encode_views(features, view_mask), view_mask)
        return Aggregated(self.project(fused), weights)


def _masked_softmax(scores: Tensor, view_mask: Tensor) -> Tensor:
    return torch.softmax(scores.masked_fill(~view_mask, float("-inf")), dim=1)


@AGGREGATORS.register("attention")
class AttentionAggregator(ViewAggregator):
    """Attention pooling: alpha = softmax_views(MLP(v_i)), f = sum_i alpha_i v_i."""

    def __init__(self, in_channels: int = 2048, latent_dim: int = 256, channels: Sequence[int] = (512, 256),
                 kernel_size: int = 3, stride: int = 2, pooled_grid: int = 1, score_hidden: int = 128) -> None:
        super().__init__(in_channels, latent_dim, channels, kernel_size, stride, pooled_grid)
        self.score = nn.Sequential(
            nn.Linear(self.encoder.out_dim, score_hidden), nn.Tanh(), nn.Linear(score_hidden, 1))

    def pool(self, views: Tensor, view_mask: Tensor) -> tuple[Tensor, Tensor]:
        weights = _masked_softmax(self.score(views).squeeze(-1), view_mask)  # (B, S)
        return torch.einsum("bs,bsd->bd", weights, views), weights


@AGGREGATORS.register("mean")
class MeanAggregator(ViewAggregator):
    """Mean pooling over the valid views."""

    def pool(self, views: Tensor, view_mask: Tensor) -> tuple[Tensor, Tensor]:
        weights = view_mask.to(views.dtype)
        weights = weights / weights.sum(1, keepdim=True)  # (B, S)
        return torch.einsum("bs,bsd->bd", weights, views), weights


@AGGREGATORS.register("max")
class MaxAggregator(ViewAggregator):
    """Channel-wise max pooling over the valid views."""

    def pool(self, views: Tensor, view_mask: Tensor) -> tuple[Tensor, Tensor]:
        fused, winner = views.masked_fill(~view_mask[..., None], float("-inf")).max(dim=1)  # (B, d_v)
        shares = nn.functional.one_hot(winner, views.shape[1]).to(views.dtype).mean(1)  # (B, S)
        return fused, shares
