"""Trainable parameters of configs/full.yaml (VGGT-1B layout) beside the paper's Table "SFT vs LoRA".

    python benchmarks/paper_param_counts.py [--config configs/full.yaml]

Every model is built on the meta device (no memory, no weights, no download: the counts do not
depend on the weights), from the config's ``model`` section as ``cadrecon fit`` would build it,
with the overrides of each row. Prints a markdown table; docs/paper.md quotes it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

PAPER_LORA = 12_524_822  # paper §IV-C-1 and Table tab:lora_vs_sft
PAPER_SFT = 142_699_741
PARTS = ("backbone", "camera_encoder", "camera_head", "aggregator", "decoder")

# (label, CadReconModule overrides): the config itself, then other LoRA targets and modes
ROWS: tuple[tuple[str, dict], ...] = (
    ("full.yaml: LoRA r=32, qkv/proj/fc1/fc2 of all 72 blocks", {}),
    ("LoRA r=32, qkv/proj/fc1/fc2 of the 48 frame+global blocks",
     {"lora_targets": r".*(frame|global)_blocks\.\d+\.(attn\.(qkv|proj)|mlp\.(fc1|fc2))"}),
    ("LoRA r=32, qkv/proj/fc1/fc2 of the 24 global blocks",
     {"lora_targets": r".*global_blocks\.\d+\.(attn\.(qkv|proj)|mlp\.(fc1|fc2))"}),
    ("LoRA r=32, qkv of all 72 blocks", {"lora_targets": ["attn.qkv"]}),
    ("LoRA r=32, qkv of the 24 global blocks", {"lora_targets": r".*global_blocks\.\d+\.attn\.qkv"}),
    ("SFT (finetune: full)", {"finetune": "full"}),
    ("backbone frozen (the heads alone)", {"finetune": "frozen"}),
)


def counts(model_section: dict, **overrides) -> dict[str, int]:
    """{"trainable", "total", and each part's trainable} of the model, built on the meta device."""
    import torch

    from cadrecon.models.finetune import parameter_counts
    from cadrecon.models.loading import build_model

    with torch.device("meta"):
        model = build_model(model_section, **overrides)
    out = dict(parameter_counts(model))
    for part in PARTS:
        module = getattr(model, part, None)
        out[part] = 0 if module is None else parameter_counts(module)["trainable"]
    return out


def model_section(config: Path) -> dict:
    import yaml

    return yaml.safe_load(config.read_text())["model"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=Path("configs/full.yaml"))
    opts = parser.parse_args()
    section = model_section(opts.config)
    print(f"| {opts.config}: variant | trainable | vs paper LoRA 12,524,822 | backbone | camera encoder "
          "| camera decoder | aggregator | sequence decoder |")
    print("|---|---|---|---|---|---|---|---|")
    for label, overrides in ROWS:
        c = counts(section, **overrides)
        ratio = c["trainable"] / (PAPER_SFT if overrides.get("finetune") == "full" else PAPER_LORA)
        versus = f"{ratio:.2f}x" + (" (of SFT 142,699,741)" if overrides.get("finetune") == "full" else "")
        print(f"| {label} | {c['trainable']:,} | {versus} | " + " | ".join(f"{c[p]:,}" for p in PARTS) + " |")


if __name__ == "__main__":
    main()
