"""Frame-attention-only backbone: VGGT's blocks without cross-view (global) attention.

Each view is encoded on its own, the paper's single-image encoder setting and the cheaper
baseline (no global blocks: at the 1B defaults 607M instead of 909M parameters, and attention cost
linear instead of quadratic in the number of views). It is ``VGGTBackbone`` with
``aa_order=("frame",)``, so its outputs are (B, S, P, C): ``output_dim == embed_dim``. It loads a
VGGT checkpoint's patch embed, tokens and frame blocks with ``strict=False`` (the global blocks
are reported as unexpected).
"""

from __future__ import annotations

from typing import Any

from cadrecon.models.backbones.base import BACKBONES
from cadrecon.models.backbones.vggt import VGGTBackbone


@BACKBONES.register("frame")
def frame_backbone(**kwargs: Any) -> VGGTBackbone:
    """``VGGTBackbone(aa_order=("frame",), **kwargs)``; takes every VGGTBackbone argument except aa_order."""
    if "aa_order" in kwargs:
        raise TypeError("the frame backbone fixes aa_order=('frame',); use the 'vggt' backbone to choose it")
    return VGGTBackbone(aa_order=("frame",), **kwargs)
