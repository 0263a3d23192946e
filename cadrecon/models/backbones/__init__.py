"""Image backbones: multi-view ViTs that turn (B, S, 3, H, W) images into per-frame token sequences.

Every backbone has the same contract as VGGT's aggregator (``vggt.py``):
``forward(images, camera_tokens=None) -> (list of per-layer (B, S, P, output_dim), patch_start_idx)``,
with the camera-condition token in slot 0 of every frame and patch tokens from ``patch_start_idx`` on.

Entries (``build(name, **kwargs)``):

- ``vggt``: VGGT-1B's aggregator (frame + global attention), state-dict compatible with the
  official checkpoints (load them with ``checkpoint.load_backbone_weights``).
- ``frame``: the same blocks with frame attention only (no cross-view attention): the
  single-image encoder setting, and the cheaper baseline.

The entry modules import torch; they are imported on the first ``build``/``names`` call so that
importing this package stays cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from cadrecon.registry import Registry

if TYPE_CHECKING:
    from torch import nn

REG: Registry = Registry("backbone")

_ENTRY_MODULES = ("cadrecon.models.backbones.vggt", "cadrecon.models.backbones.frame")


def _register_entries() -> None:
    for module in _ENTRY_MODULES:
        importlib.import_module(module)  # registering happens at import; later imports are no-ops


def build(name: str, **kwargs: Any) -> "nn.Module":
    """Construct the backbone ``name`` with ``kwargs`` (defaults live in the entry's signature)."""
    _register_entries()
    return REG.build(name, **kwargs)


def names() -> list[str]:
    """The registered backbone names."""
    _register_entries()
    return REG.names()
