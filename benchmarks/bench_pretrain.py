"""Pretraining step cost: configs/pretrain.yaml's module against configs/quickstart.yaml's fine-tuning
module (the same backbone), one optimizer step each on the same batch shape, in one run.

    python benchmarks/bench_pretrain.py [--steps 5] [--batch 16] [--views 5] [--out benchmarks/results/pretrain_speed.md]

Batches are synthetic (random views, a foreground disc of depth 2 per view, the benchmark's
camera layout), so only compute is measured, not data loading. CPU s/step is this process's CPU
time (all threads); wall s/step depends on what else shares the cores; peak RSS is the
process's maximum resident set after both runs (the larger of the two).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]


def fake_batch(batch: int, views: int, size: int) -> dict:
    torch.manual_seed(0)
    angles = torch.linspace(0, 2 * torch.pi, views + 1)[:views]
    extrinsics = torch.zeros(batch, views, 3, 4)
    for v, a in enumerate(angles):  # cameras on a circle, looking at the origin from distance 2.5
        c, s = torch.cos(a), torch.sin(a)
        extrinsics[:, v, :, :3] = torch.tensor([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
        extrinsics[:, v, 2, 3] = 2.5
    intrinsics = torch.tensor([[size * 1.2, 0, (size - 1) / 2], [0, size * 1.2, (size - 1) / 2], [0, 0, 1]])
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    disc = ((yy - size / 2) ** 2 + (xx - size / 2) ** 2) < (size / 3) ** 2
    cad = torch.full((batch, 60, 17), -1, dtype=torch.int64)
    cad[:, :, 0] = 3  # EOS everywhere but a circle sketch and one extrusion
    cad[:, 0, :1], cad[:, 1, :1], cad[:, 2, :1] = 4, 2, 5
    cad[:, 1, [1, 2, 5]] = torch.tensor([128, 128, 64])
    cad[:, 2, 6:17] = torch.tensor([128, 128, 128, 128, 128, 128, 64, 160, 128, 0, 0])
    return {"images": torch.rand(batch, views, 3, size, size), "view_mask": torch.ones(batch, views, dtype=torch.bool),
            "has_camera": torch.ones(batch, views, dtype=torch.bool), "extrinsics": extrinsics,
            "intrinsics": intrinsics.expand(batch, views, 3, 3).clone(), "depths": disc.float().expand(batch, views, -1, -1) * 2,
            "cad": cad, "id": [str(i) for i in range(batch)]}


def time_steps(module, loss_of, batch: dict, steps: int) -> tuple[float, float]:
    """(median CPU s/step, median wall s/step) of forward + backward + Adam step, after one warm-up."""
    module.train()
    optimizer = torch.optim.Adam([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    cpu, wall = [], []
    for step in range(steps + 1):
        c0, w0 = time.process_time(), time.perf_counter()
        loss = loss_of(module, batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step:
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - w0)
    return statistics.median(cpu), statistics.median(wall)


def machine() -> str:
    """The CPU's model name where Linux tells it (platform.processor() is often empty)."""
    try:
        with open("/proc/cpuinfo") as info:
            return next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--views", type=int, default=5, help="views per sample (training draws 2..8: mean 5)")
    parser.add_argument("--out", default=None, help="write the markdown table here")
    options = parser.parse_args()

    from cadrecon.models.module import CadReconModule
    from cadrecon.models.pretrain import GeometricPretrainModule

    pretrain_cfg = yaml.safe_load((ROOT / "configs" / "pretrain.yaml").read_text())
    quickstart_cfg = yaml.safe_load((ROOT / "configs" / "quickstart.yaml").read_text())
    size = pretrain_cfg["data"]["image_size"]
    batch = fake_batch(options.batch, options.views, size)

    finetune_model = {**quickstart_cfg["model"], "eval_geometry": False}
    runs = [("pretrain (configs/pretrain.yaml)", GeometricPretrainModule(**pretrain_cfg["model"]),
             lambda module, b: module._step(b)[1]["loss"]),
            ("fine-tune (configs/quickstart.yaml)", CadReconModule(**finetune_model),
             lambda module, b: module._losses(b, module(b))["loss"])]
    rows = []
    for name, module, loss_of in runs:
        cpu, wall = time_steps(module, loss_of, batch, options.steps)
        trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
        rows.append((name, trainable, cpu, wall))
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ratio = rows[0][2] / rows[1][2]

    lines = [f"# Pretraining step cost ({datetime.date.today().isoformat()}, {machine()}, {os.cpu_count()} cores, "
             f"{torch.get_num_threads()} threads, torch {torch.__version__})", "",
             f"`python benchmarks/bench_pretrain.py --steps {options.steps} --batch {options.batch} --views {options.views}` "
             f"({options.batch} samples x {options.views} views x {size}^2 per step, synthetic batches)", "",
             "| module | trainable params | CPU s/step | wall s/step | steps/s (wall) |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {name} | {trainable:,} | {cpu:.3f} | {wall:.3f} | {1 / wall:.2f} |" for name, trainable, cpu, wall in rows]
    lines += ["", f"Pretraining costs {ratio:.2f}x the CPU time of a fine-tuning step. Peak RSS of the process: {peak_mib:.0f} MiB."]
    text = "\n".join(lines) + "\n"
    print(text)
    if options.out:
        Path(options.out).write_text(text)


if __name__ == "__main__":
    main()
