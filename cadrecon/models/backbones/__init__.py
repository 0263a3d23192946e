"""Image backbones: multi-view ViTs that turn (B, S, 3, H, W) images into per-frame token sequences.

Registry ``BACKBONES`` ("backbone"); every entry meets the :class:`Backbone` protocol
(``base.py``), the contract of VGGT's aggregator:
``forward(images, camera_tokens=None) -> (list of per-layer (B, S, P, output_dim), patch_start_idx)``,
with the camera-condition token in slot 0 of every frame and patch tokens from ``patch_start_idx`` on.

- ``vggt``: VGGT-1B's aggregator (frame + global attention), state-dict compatible with the
  official checkpoints (load them with ``checkpoint.load_backbone_weights``).
- ``frame``: the same blocks with frame attention only (no cross-view attention): the
  single-image encoder setting, and the cheaper baseline.
"""

from __future__ import annotations

from typing import Any

from cadrecon.models.backbones import frame, vggt  # noqa: F401  (register the entries)
from cadrecon.models.backbones.base import BACKBONES, Backbone


def build(name: str, **kwargs: Any) -> Backbone:
    """Construct the backbone ``name`` with ``kwargs`` (defaults live in the entry's signature)."""
    return BACKBONES.build(name, **kwargs)


__all__ = ["BACKBONES", "Backbone", "build"]
