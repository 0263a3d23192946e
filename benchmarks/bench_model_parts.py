"""The non-backbone model parts: parameter counts and CPU forward+backward time.

    python benchmarks/bench_model_parts.py [--views 8] [--repeats 3] [--out benchmarks/results/model_parts.md]

Two sizes: "full" = the parts' defaults on VGGT-1B features (C = 1024, features 2C = 2048, 518 px
input -> 37 x 37 patches), and "quickstart" = configs/quickstart.yaml (C = 64, 112 px -> 8 x 8).
Parameter counts of whole models add the 1B backbone (built on the meta device) in each
fine-tuning mode. Times are the best of ``--repeats`` runs of one forward + backward of each part
for one sample of ``--views`` views, one thread.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import time
from pathlib import Path

import torch
from torch import nn

from cadrecon.models.aggregators import AGGREGATORS
from cadrecon.models.camera_condition import CameraConditionDecoder, CameraConditionEncoder
from cadrecon.models.decoder import SequenceDecoder
from cadrecon.models.finetune import apply_finetuning, parameter_counts
from cadrecon.models.losses import LossSet

SIZES = {
    "full": dict(embed_dim=1024, grid=37, image=518, camera_encoder={}, camera_decoder={}, aggregator={},
                 latent_dim=256, decoder={}),
    "quickstart": dict(embed_dim=64, grid=8, image=112, camera_encoder=dict(depth=1, num_heads=4),
                       camera_decoder=dict(hidden_dim=64), aggregator=dict(channels=[64]), latent_dim=128,
                       decoder=dict(d_model=128, num_layers=2, num_heads=4, dim_feedforward=256, dropout=0.0)),
}


def build_parts(size: dict, aggregator: str = "attention") -> dict[str, nn.Module]:
    c = size["embed_dim"]
    return {
        "camera encoder": CameraConditionEncoder(embed_dim=c, **size["camera_encoder"]),
        "camera decoder": CameraConditionDecoder(in_dim=2 * c, **size["camera_decoder"]),
        f"aggregator ({aggregator})": AGGREGATORS.build(aggregator, in_channels=2 * c, latent_dim=size["latent_dim"],
                                                        **size["aggregator"]),
        "sequence decoder": SequenceDecoder(latent_dim=size["latent_dim"], **size["decoder"]),
    }


def best_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def time_parts(size: dict, views: int, repeats: int) -> list[tuple[str, float]]:
    torch.manual_seed(0)
    parts = build_parts(size)
    c, grid, hw = size["embed_dim"], size["grid"], (size["image"], size["image"])
    extrinsics = torch.cat([torch.eye(3).expand(1, views, 3, 3), torch.randn(1, views, 3, 1)], -1)
    intrinsics = torch.tensor([[300.0, 0, hw[1] / 2], [0, 300.0, hw[0] / 2], [0, 0, 1]]).expand(1, views, 3, 3)
    features = torch.randn(1, views, grid, grid, 2 * c)
    camera_features = torch.randn(1, views, 2 * c)
    latent = torch.randn(1, size["latent_dim"])
    cad = torch.full((1, 60, 17), -1, dtype=torch.long)
    cad[0, :, 0] = 3
    cad[0, :4, 0] = torch.tensor([4, 2, 5, 3])
    cad[0, 1, [1, 2, 5]] = torch.tensor([128, 128, 40])
    cad[0, 2, 6:] = 128
    cad[0, 2, 15:] = 0
    losses = LossSet([{"name": "cad"}])
    runs = {
        "camera encoder": lambda m: m(extrinsics, intrinsics, hw).sum(),
        "camera decoder": lambda m: m(camera_features).sum(),
        "aggregator (attention)": lambda m: m(features).latent.sum(),
        "sequence decoder": lambda m: losses(**m(latent)._asdict(), cad=cad)["loss"],
    }
    out = []
    for name, module in parts.items():
        module.train()

        def step(module=module, run=runs[name]):
            module.zero_grad(set_to_none=True)
            run(module).backward()

        out.append((name, best_time(step, repeats)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/model_parts.md"))
    opts = parser.parse_args()
    torch.set_num_threads(1)
    lines = [f"# Model parts ({datetime.date.today()}, {platform.node()}, torch {torch.__version__}, 1 thread)", "",
             f"`python benchmarks/bench_model_parts.py --views {opts.views} --repeats {opts.repeats}`", "",
             "## Parameters", "", "| size | part | parameters |", "|---|---|---|"]
    heads_total = {}
    for size_name, size in SIZES.items():
        parts = build_parts(size)
        for name in ("mean", "max"):
            parts[f"aggregator ({name})"] = build_parts(size, name)[f"aggregator ({name})"]
        for name, module in parts.items():
            lines.append(f"| {size_name} | {name} | {parameter_counts(module)['total']:,} |")
        heads_total[size_name] = sum(parameter_counts(m)["total"] for n, m in parts.items()
                                     if n not in ("aggregator (mean)", "aggregator (max)"))
        lines.append(f"| {size_name} | **all parts (attention aggregator)** | **{heads_total[size_name]:,}** |")

    from cadrecon.models import backbones

    lines += ["", "## Whole model at the full size (VGGT-1B backbone + the parts above)", "",
              "| fine-tuning | backbone trainable | model trainable | model total |", "|---|---|---|---|"]
    for mode, kwargs in (("lora r=32 (all blocks)", {}), ("lora r=32 (frame+global blocks)", dict(
            target_modules=r".*(frame|global)_blocks\.\d+\.(attn\.(qkv|proj)|mlp\.(fc1|fc2))")),
            ("full", {}), ("frozen", {})):
        with torch.device("meta"):
            backbone = backbones.build("vggt")
        apply_finetuning(backbone, mode.split(" ")[0], **kwargs)
        counts = parameter_counts(backbone)
        lines.append(f"| {mode} | {counts['trainable']:,} | {counts['trainable'] + heads_total['full']:,} "
                     f"| {counts['total'] + heads_total['full']:,} |")

    lines += ["", f"## Forward + backward, one sample of {opts.views} views (best of {opts.repeats})", "",
              "| size | part | ms |", "|---|---|---|"]
    for size_name, size in SIZES.items():
        for name, seconds in time_parts(size, opts.views, opts.repeats):
            lines.append(f"| {size_name} | {name} | {seconds * 1e3:.1f} |")
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    opts.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
