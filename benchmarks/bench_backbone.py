"""Backbone benchmark: parameter counts of the 1B configuration and its fine-tuning modes, analytic FLOPs
(cross-checked with torch.utils.flop_counter on a small configuration), CPU forward+backward time.

    python benchmarks/bench_backbone.py [--out benchmarks/results/backbone.md] [--repeats 3]

The 1B models are built on the meta device (no memory, no init). LoRA counts are analytic,
rank * (in + out) per targeted Linear (LoRA's A: in x r, B: r x out), checked against peft on a
small configuration. FLOPs count a multiply-add as 2: Linear layers 24*C^2 per token and block
(qkv 3C^2, proj C^2, MLP 2*C*hidden with hidden 4C), attention 4*N^2*C per sequence of N tokens
(QK^T and AV), and the patch convolution; norms, softmax and RoPE are left out.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import re
import statistics
import time
from pathlib import Path

import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from cadrecon.models.backbones import build
from cadrecon.models.backbones.dinov2 import DinoVisionTransformer

LORA_RANK = 32
# The paper's setting: LoRA on the attention and MLP Linears of the aggregator's frame/global blocks.
LORA_TARGETS = r"(frame|global)_blocks\.\d+\.(attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)"
LORA_TARGETS_WITH_DINO = r"(frame_blocks|global_blocks|patch_embed\.blocks)\.\d+\.(attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)"

# CPU timing configurations: (name, backbone kwargs, batch, views, image side).
CPU_CONFIGS = [
    ("quickstart (configs/quickstart.yaml's backbone)",
     dict(img_size=112, embed_dim=64, depth=2, num_heads=4, patch_embed="conv"), 16, 8, 112),
    ("tiny (fixture size)", dict(img_size=56, embed_dim=64, depth=2, num_heads=4,
                                 patch_embed={"type": "dinov2", "depth": 2, "num_heads": 4}), 2, 3, 56),
    ("small", dict(img_size=112, embed_dim=192, depth=4, num_heads=3,
                   patch_embed={"type": "dinov2", "depth": 4, "num_heads": 3}), 2, 4, 112),
    ("medium (ViT-S width)", dict(img_size=224, embed_dim=384, depth=6, num_heads=6,
                                  patch_embed={"type": "dinov2", "depth": 6, "num_heads": 6}), 1, 4, 224),
]


def numel(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def parameter_parts(model: nn.Module) -> dict[str, int]:
    parts = {name: numel(child) for name, child in model.named_children() if numel(child)}
    parts.update({name: p.numel() for name, p in model.named_parameters(recurse=False)})
    return parts


def lora_parameters(model: nn.Module, targets: str, rank: int = LORA_RANK) -> tuple[int, int]:
    """(analytic LoRA parameter count, number of targeted Linears) for the modules fully matching ``targets``."""
    linears = [m for name, m in model.named_modules() if isinstance(m, nn.Linear) and re.fullmatch(targets, name)]
    return sum(rank * (m.in_features + m.out_features) for m in linears), len(linears)


def peft_lora_parameters(model: nn.Module, targets: str, rank: int) -> int:
    """LoRA parameters peft actually adds (the cross-check of the analytic count)."""
    from peft import LoraConfig, inject_adapter_in_model

    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=rank, target_modules=targets), model)
    return sum(p.numel() for name, p in model.named_parameters() if "lora_" in name)


def analytic_flops(model: nn.Module, batch: int, frames: int, height: int, width: int) -> dict[str, float]:
    """Forward FLOPs per component (see the module docstring for the formula)."""
    grid_h, grid_w = model.patch_grid(height, width)
    patches = grid_h * grid_w
    images = batch * frames
    dim = model.embed_dim
    flops: dict[str, float] = {}

    def linear(block_count: int, tokens: int, width_: int, mlp_hidden: int) -> float:
        return block_count * tokens * 2 * width_ * (4 * width_ + 2 * mlp_hidden)

    embed = model.patch_embed
    patch = embed.patch_embed if isinstance(embed, DinoVisionTransformer) else embed
    flops["patch conv"] = images * patches * 2 * patch.proj.in_channels * patch.patch_size**2 * dim
    if isinstance(embed, DinoVisionTransformer):
        dino_tokens = 1 + embed.num_register_tokens + patches
        hidden = embed.blocks[0].mlp.fc1.out_features
        flops["DINO linear"] = linear(len(embed.blocks), images * dino_tokens, dim, hidden)
        flops["DINO attention"] = len(embed.blocks) * images * 4 * dino_tokens**2 * dim
    tokens = model.patch_start_idx + patches
    for kind in model.aa_order:
        blocks = getattr(model, f"{kind}_blocks")
        hidden = blocks[0].mlp.fc1.out_features
        flops[f"{kind} linear"] = linear(len(blocks), images * tokens, dim, hidden)
        sequences, length = (images, tokens) if kind == "frame" else (batch, frames * tokens)
        flops[f"{kind} attention"] = len(blocks) * sequences * 4 * length**2 * dim
    flops["total"] = sum(flops.values())
    return flops


def counted_flops(model: nn.Module, images: torch.Tensor) -> dict[str, int]:
    """torch.utils.flop_counter on a forward; the math SDPA backend makes attention visible as bmm."""
    with FlopCounterMode(display=False) as counter, torch.no_grad(), sdpa_kernel(SDPBackend.MATH):
        model.eval()(images)
    return {str(op).removeprefix("aten."): int(n) for op, n in counter.get_flop_counts()["Global"].items()}


def time_forward_backward(model: nn.Module, images: torch.Tensor, repeats: int) -> tuple[float, float]:
    """Median (CPU seconds, wall seconds) of one training step's forward + backward, all parameters trainable.

    With one thread the process CPU time is the wall time of an idle machine, and it is far less
    disturbed than wall time when other jobs share the cores.
    """
    model.train()
    cpu, wall = [], []
    for _ in range(repeats + 1):  # the first run warms up allocators
        model.zero_grad(set_to_none=True)
        cpu_start, wall_start = time.process_time(), time.perf_counter()
        outputs, _ = model(images)
        outputs[-1].float().square().mean().backward()
        cpu.append(time.process_time() - cpu_start)
        wall.append(time.perf_counter() - wall_start)
    return statistics.median(cpu[1:]), statistics.median(wall[1:])


def fmt(n: float) -> str:
    return f"{n:,.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "backbone.md")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    lines = [
        "# Backbone benchmark",
        "",
        f"`python benchmarks/bench_backbone.py` on {platform.node()} ({platform.processor() or platform.machine()}, "
        f"torch {torch.__version__}, 1 thread), {datetime.date.today().isoformat()}.",
        "",
    ]

    with torch.device("meta"):
        vggt, frame = build("vggt"), build("frame")
    lines += ["## Parameters of the 1B configuration (meta device)", "", "| part | vggt | frame |", "|---|---:|---:|"]
    vggt_parts, frame_parts = parameter_parts(vggt), parameter_parts(frame)
    for name, count in vggt_parts.items():
        lines.append(f"| {name} | {fmt(count)} | {fmt(frame_parts.get(name, 0))} |")
    lines += [f"| **total** | **{fmt(numel(vggt))}** | **{fmt(numel(frame))}** |", ""]

    lora, lora_linears = lora_parameters(vggt, LORA_TARGETS)
    lora_dino, dino_linears = lora_parameters(vggt, LORA_TARGETS_WITH_DINO)
    lines += [
        f"## Trainable backbone parameters per fine-tuning mode (1B `vggt`, LoRA rank {LORA_RANK})",
        "",
        "| mode | trainable | of total |",
        "|---|---:|---:|",
        f"| full | {fmt(numel(vggt, trainable_only=True))} | all but DINO's unused `mask_token` |",
        f"| lora: qkv, proj, fc1, fc2 of frame+global blocks ({lora_linears} Linears) | {fmt(lora)} | "
        f"{100 * lora / numel(vggt):.2f} % (adapters on top of the frozen {fmt(numel(vggt))}) |",
        f"| lora, DINO blocks too ({dino_linears} Linears) | {fmt(lora_dino)} | {100 * lora_dino / numel(vggt):.2f} % |",
        "| frozen | 0 | 0 % |",
        "",
    ]
    small_kwargs = next(kwargs for name, kwargs, *_ in CPU_CONFIGS if name == "small")
    small = build("vggt", **small_kwargs)
    analytic_small, _ = lora_parameters(small, LORA_TARGETS)
    peft_small = peft_lora_parameters(small, LORA_TARGETS, LORA_RANK)
    lines += [
        f"LoRA count check on the `small` configuration: analytic {fmt(analytic_small)}, peft "
        f"`inject_adapter_in_model` {fmt(peft_small)} ({'equal' if analytic_small == peft_small else 'DIFFERENT'}).",
        "",
    ]

    lines += ["## Forward FLOPs of the 1B `vggt` (analytic)", "",
              "| component | S=1 518² | S=8 518² | S=8 392x518 | S=16 518² |", "|---|---:|---:|---:|---:|"]
    settings = [(1, 518, 518), (8, 518, 518), (8, 392, 518), (16, 518, 518)]
    tables = [analytic_flops(vggt, 1, s, h, w) for s, h, w in settings]
    for name in tables[0]:
        lines.append(f"| {name} | " + " | ".join(f"{t[name] / 1e12:.2f} T" for t in tables) + " |")
    eight = tables[1]["total"]
    lines += [
        "",
        f"S=8 at 518²: **{eight / 1e12:.1f} TFLOP** forward (≈ {3 * eight / 1e12:.0f} TFLOP forward+backward "
        f"for full fine-tuning; gradient checkpointing adds one more forward). The frame-only backbone at the "
        f"same size: {analytic_flops(frame, 1, 8, 518, 518)['total'] / 1e12:.1f} TFLOP.",
        "",
    ]

    check_model = build("vggt", **small_kwargs)
    batch, views, side = 1, 3, 112
    counted = counted_flops(check_model, torch.rand(batch, views, 3, side, side))
    predicted = analytic_flops(check_model, batch, views, side, side)
    linear_predicted = sum(v for k, v in predicted.items() if k.endswith("linear"))
    attention_predicted = sum(v for k, v in predicted.items() if k.endswith("attention"))
    lines += [
        f"Cross-check with `torch.utils.flop_counter` (`small` configuration, {views} views at {side}², math SDPA):",
        "",
        "| | analytic | counted |",
        "|---|---:|---:|",
        f"| Linear layers (addmm) | {fmt(linear_predicted)} | {fmt(counted.get('addmm', 0))} |",
        f"| attention (bmm) | {fmt(attention_predicted)} | {fmt(counted.get('bmm', 0))} |",
        f"| patch conv (convolution) | {fmt(predicted['patch conv'])} | {fmt(counted.get('convolution', 0))} |",
        "",
    ]

    lines += ["## CPU forward+backward (training step, all parameters trainable, fp32, 1 thread)", "",
              "| configuration | params | batch x views x size | CPU s/step | CPU s/step, grad ckpt | CPU s/sample | wall s/step |",
              "|---|---:|---|---:|---:|---:|---:|"]
    for name, kwargs, batch, views, side in CPU_CONFIGS:
        model = build("vggt", **kwargs)
        images = torch.rand(batch, views, 3, side, side)
        model.gradient_checkpointing = False
        plain, plain_wall = time_forward_backward(model, images, args.repeats)
        model.gradient_checkpointing = True
        checkpointed, _ = time_forward_backward(model, images, args.repeats)
        embed = kwargs["patch_embed"]
        embed_name = f"DINO depth {embed['depth']}" if isinstance(embed, dict) else f"{embed} patch embed"
        lines.append(f"| {name}: C={kwargs['embed_dim']}, depth {kwargs['depth']}+{kwargs['depth']}, {embed_name} | "
                     f"{fmt(numel(model))} | {batch} x {views} x {side}² | "
                     f"{plain:.3f} | {checkpointed:.3f} | {plain / batch:.3f} | {plain_wall:.3f} |")
    lines += ["", f"A sample is one object with all its views. Median of {args.repeats} steps after a warm-up. "
              "CPU seconds of this process (1 thread); wall seconds depend on what else shares the 2 cores.", ""]

    text = "\n".join(lines)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
