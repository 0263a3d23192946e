"""Fine-tuning modes of the backbone (paper §III-D "Training", Table "SFT vs LoRA").

* ``lora``: low-rank adapters (peft) on the backbone's Linear layers, everything else of the
  backbone frozen. The default targets are every transformer block of the VGGT backbone: the
  attention ``qkv``/``proj`` and MLP ``fc1``/``fc2`` of ``frame_blocks``, ``global_blocks`` and the
  DINOv2 patch embed's ``blocks`` (peft matches a name or a ``.name`` suffix; a single string is a
  full-match regex, e.g. ``r".*(frame|global)_blocks\\.\\d+\\.attn\\.(qkv|proj)"``).
* ``full``: the backbone trains as it is built (the paper's SFT): every parameter except those
  the backbone itself freezes (VGGT's unused DINOv2 ``mask_token``, which would otherwise never
  get a gradient, an error under DDP).
* ``frozen``: no backbone parameter trains.

Apply a mode once, to a freshly built (or loaded) backbone.

The camera encoder/decoder, aggregator and sequence decoder always train; pass only the
backbone here (peft freezes every non-adapter parameter of the module it is given). Load
pretrained weights before applying LoRA: the adapted Linears move their weights to
``<name>.base_layer.weight`` until :func:`merge_lora` folds the adapters back, after which the
state dict has the official key names again.

LoRA sizes at rank r: a Linear(i, o) gains r (i + o) parameters, so a VGGT block (C = 1024) gains
16384 r: 524,288 at r = 32, and the 72 blocks of VGGT-1B (24 DINO, 24 frame, 24 global) 37.7M.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from torch import nn

FinetuneMode = Literal["lora", "full", "frozen"]
LORA_TARGETS = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")


def apply_finetuning(backbone: nn.Module, mode: FinetuneMode = "lora", rank: int = 32, alpha: float | None = None,
                     dropout: float = 0.0, target_modules: str | Sequence[str] = LORA_TARGETS) -> nn.Module:
    """Set ``backbone`` up for ``mode`` in place and return it.

    LoRA: ``rank`` r, scaling ``alpha / r`` (``alpha`` None: alpha = r, scaling 1), ``dropout`` on
    the adapter input. The adapters start at zero, so the output is unchanged until training.
    """
    if mode == "frozen":
        backbone.requires_grad_(False)
    elif mode == "lora":
        from peft import LoraConfig, inject_adapter_in_model  # peft imports transformers: seconds

        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        targets = target_modules if isinstance(target_modules, str) else list(target_modules)
        config = LoraConfig(r=rank, lora_alpha=rank if alpha is None else alpha, lora_dropout=dropout,
                            target_modules=targets)
        inject_adapter_in_model(config, backbone)
    elif mode != "full":  # full: the backbone trains as built
        raise ValueError(f"fine-tuning mode must be 'lora', 'full' or 'frozen', got {mode!r}")
    return backbone


def merge_lora(backbone: nn.Module) -> nn.Module:
    """Fold every LoRA adapter of ``backbone`` into its base Linear and drop the adapter, in place.

    The result computes what the adapted module computed, with plain ``nn.Linear`` layers and the
    original state-dict keys (for inference and export). A module without adapters is returned as is.
    """
    from peft.tuners.tuners_utils import BaseTunerLayer

    adapted = [name for name, module in backbone.named_modules() if isinstance(module, BaseTunerLayer)]
    for name in adapted:
        parent_name, _, child_name = name.rpartition(".")
        parent = backbone.get_submodule(parent_name)
        layer = getattr(parent, child_name)
        layer.merge()
        setattr(parent, child_name, layer.get_base_layer())
    return backbone


def parameter_counts(module: nn.Module) -> dict[str, int]:
    """{"trainable": parameters with requires_grad, "total": all parameters} (shared ones once)."""
    trainable = total = 0
    for parameter in module.parameters():
        total += parameter.numel()
        trainable += parameter.numel() if parameter.requires_grad else 0
    return {"trainable": trainable, "total": total}
