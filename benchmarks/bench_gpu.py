"""GPU training benchmark of configs/full.yaml: one device, the paper's model and batch.

    python benchmarks/bench_gpu.py [--config configs/full.yaml] [--checkpoint VGGT-1B.pt]
        [--steps 20] [--warmup 5] [--peak-tflops 989] [--output benchmarks/results/gpu.md]
    python benchmarks/bench_gpu.py --shrink --steps 2 --warmup 1     # CPU, tiny sizes (CI)

The model is the config's (VGGT-1B layout, LoRA r=32, gradient checkpointing, 518 px, batch 4 of
8 views, bf16-mixed on a GPU), with random backbone weights unless ``--checkpoint`` names the
official file (the speed is the same; nothing is downloaded). Batches are synthetic but follow
the loader's contract (uint8 images made float on the device, valid programs), and each step is
Lightning's whole training step (forward, backward, clipping, optimizer), so the numbers are
what ``cadrecon fit`` gets per GPU with the loader keeping up.

Reported: step time (median over ``--steps`` after ``--warmup``), samples/s, peak GPU memory,
the forward FLOPs of one sample counted by ``torch.utils.flop_counter`` (the paper's floor is
34.8 TFLOP per 8 x 518^2 sample) and the step time's ratio to the time those forward FLOPs take
at the device's peak (``--peak-tflops``; a training step with LoRA and checkpointing costs about
3 forwards: forward, recomputation, backward of the activations), and the backbone's (VGGT's
aggregator's) forward alone at 1, 4 and 10 views.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # measure this working tree, not whichever cadrecon is installed

PAPER_FORWARD_TFLOP = 34.8  # per 8 x 518^2 sample (the paper's figure)
PEAK_BF16_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0, "L40S": 362.0}  # dense bf16
AGGREGATOR_VIEWS = (1, 4, 10)
# --shrink: the same code path at the smallest sizes (tests/configs/tiny.yaml's model)
SHRUNK_MODEL = {
    "backbone_kwargs": {"img_size": 28, "patch_embed": "conv", "embed_dim": 32, "depth": 1, "num_heads": 2,
                        "gradient_checkpointing": True},
    "camera_encoder_kwargs": {"depth": 1, "num_heads": 2}, "camera_decoder_kwargs": {"hidden_dim": 32},
    "aggregator_kwargs": {"channels": [32]}, "latent_dim": 32, "lora_rank": 4,
    "decoder_kwargs": {"d_model": 32, "num_layers": 1, "num_heads": 2, "dim_feedforward": 64, "dropout": 0.1},
}


def model_kwargs(config: dict[str, Any], checkpoint: str | None, shrink: bool) -> dict[str, Any]:
    """The config's model arguments; the backbone checkpoint only if given (else random weights)."""
    kwargs = copy.deepcopy(config["model"])
    kwargs["backbone_checkpoint"] = checkpoint
    kwargs["eval_geometry"] = False
    if shrink:
        for key, value in SHRUNK_MODEL.items():
            kwargs[key] = {**kwargs.get(key, {}), **value} if isinstance(value, dict) else value
    return kwargs


def synthetic_batch(batch_size: int, views: int, size: int) -> dict[str, Any]:
    """A loader batch (cadrecon.data.batch's contract, uint8 images): random views, a circle
    extruded as every program."""
    from cadrecon.cad.constants import CIRCLE_IDX, EOS_IDX, EXT_IDX, N_POINTS_GT, PAD_VAL, SOL_IDX
    from cadrecon.cad.deepcad_io import pad_vector

    program = np.full((4, 17), PAD_VAL, np.int64)
    program[:, 0] = [SOL_IDX, CIRCLE_IDX, EXT_IDX, EOS_IDX]
    program[1, [1, 2, 5]] = [128, 128, 64]
    program[2, 6:17] = [128, 128, 128, 128, 128, 128, 100, 140, 128, 0, 0]
    generator = torch.Generator().manual_seed(0)
    K = torch.tensor([[1.2 * size, 0, (size - 1) / 2], [0, 1.2 * size, (size - 1) / 2], [0, 0, 1]])
    extrinsics = torch.cat([torch.eye(3), torch.tensor([[0.0], [0.0], [2.0]])], dim=1)
    return {
        "id": [f"synthetic{i}" for i in range(batch_size)],
        "images": torch.randint(0, 256, (batch_size, views, size, size, 3), dtype=torch.uint8, generator=generator),
        "intrinsics": K.expand(batch_size, views, 3, 3).clone(),
        "extrinsics": extrinsics.expand(batch_size, views, 3, 4).clone(),
        "has_camera": torch.ones(batch_size, views, dtype=torch.bool),
        "view_index": torch.arange(views).expand(batch_size, views).clone(),
        "view_mask": torch.ones(batch_size, views, dtype=torch.bool),
        "cad": torch.from_numpy(pad_vector(program)).expand(batch_size, -1, -1).clone(),
        "cad_length": torch.full((batch_size,), len(program)),
        "points": torch.rand(batch_size, N_POINTS_GT, 3, generator=generator) - 0.5,
    }


def device_peak_tflops(given: float | None) -> float | None:
    if given is not None:
        return given
    if torch.cuda.is_available():
        name = torch.cuda.get_device_name()
        return next((peak for key, peak in PEAK_BF16_TFLOPS.items() if key in name), None)
    return None


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def measure(args: argparse.Namespace) -> dict[str, Any]:
    import lightning.pytorch as pl
    from torch.utils.data import DataLoader, IterableDataset
    from torch.utils.flop_counter import FlopCounterMode

    from cadrecon.data.batch import images_to_float
    from cadrecon.models.module import CadReconModule

    config = yaml.safe_load(Path(args.config).read_text())
    cuda = torch.cuda.is_available()
    size = SHRUNK_MODEL["backbone_kwargs"]["img_size"] if args.shrink else config["data"]["image_size"]
    batch_size = 2 if args.shrink else config["data"]["batch_size"]
    views = config["data"]["eval_views"]  # 8: the paper's training maximum and test setting
    precision = "bf16-mixed" if cuda else "32-true"
    torch.manual_seed(0)
    model = CadReconModule(**model_kwargs(config, args.checkpoint, args.shrink))
    batch = synthetic_batch(batch_size, views, size)

    class Repeat(IterableDataset):
        def __iter__(self):
            for _ in range(args.warmup + args.steps):
                yield batch

    class SyntheticData(pl.LightningDataModule):
        def train_dataloader(self):
            return DataLoader(Repeat(), batch_size=None)

        def on_after_batch_transfer(self, moved, dataloader_idx):
            return images_to_float(moved)  # as the shard DataModule does, on the device

    class StepTimes(pl.Callback):
        def __init__(self) -> None:
            self.times: list[float] = []
            self._started = 0.0

        def on_train_batch_start(self, trainer, module, *_):
            if trainer.global_step == args.warmup and cuda:
                torch.cuda.reset_peak_memory_stats()
            sync()
            self._started = time.perf_counter()

        def on_train_batch_end(self, trainer, module, *_):
            sync()
            self.times.append(time.perf_counter() - self._started)

    timer = StepTimes()
    trainer = pl.Trainer(accelerator="gpu" if cuda else "cpu", devices=1, precision=precision,
                         max_steps=args.warmup + args.steps, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                         gradient_clip_val=config["trainer"].get("gradient_clip_val"), callbacks=[timer])
    trainer.fit(model, datamodule=SyntheticData())
    peak_memory = torch.cuda.max_memory_allocated() / 2**30 if cuda else None
    step_s = statistics.median(timer.times[args.warmup:])

    device = torch.device("cuda" if cuda else "cpu")
    model = model.to(device).eval()
    one = images_to_float({k: v[:1].to(device) if torch.is_tensor(v) else v[:1] for k, v in batch.items()})
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cuda)
    # one sample, with autograd on: torch's FLOP counter fails on LoRA's frozen layers under no_grad
    with autocast, FlopCounterMode(display=False) as counter:
        model(one)
    forward_tflop = counter.get_total_flops() / 1e12  # per sample

    aggregator_ms = {}
    for n in AGGREGATOR_VIEWS:
        images = torch.rand(1, n, 3, size, size, device=device)
        times = []
        with torch.no_grad(), autocast:
            for _ in range(1 + args.repeats):
                sync()
                started = time.perf_counter()
                model.backbone(images)
                sync()
                times.append(time.perf_counter() - started)
        aggregator_ms[n] = 1000 * statistics.median(times[1:])

    peak = device_peak_tflops(args.peak_tflops)
    floor_s = batch_size * forward_tflop / peak if peak else None
    return {"device": torch.cuda.get_device_name() if cuda else platform.processor() or "CPU",
            "precision": precision, "size": size, "batch_size": batch_size, "views": views,
            "step_s": step_s, "samples_per_s": batch_size / step_s, "peak_memory_gib": peak_memory,
            "forward_tflop_per_sample": forward_tflop, "peak_tflops": peak,
            "floor_ratio": step_s / floor_s if floor_s else None,
            "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
            "parameters": sum(p.numel() for p in model.parameters()), "aggregator_ms": aggregator_ms,
            "steps": args.steps, "warmup": args.warmup}


def report(result: dict[str, Any], args: argparse.Namespace) -> list[str]:
    r = result
    scale = "shrunk (--shrink: tiny model, 28 px)" if args.shrink else f"{Path(args.config).name} as configured"
    lines = [
        f"- date: {datetime.date.today().isoformat()}; device: {r['device']}; torch {torch.__version__}",
        f"- command: `python benchmarks/bench_gpu.py {' '.join(sys.argv[1:])}`",
        f"- model: {scale}; {r['parameters'] / 1e6:.1f} M parameters, {r['trainable'] / 1e6:.2f} M trainable; "
        f"backbone weights {'from ' + args.checkpoint if args.checkpoint else 'random (no checkpoint)'}",
        f"- batch {r['batch_size']} x {r['views']} views at {r['size']}^2, {r['precision']}, "
        f"median of {r['steps']} steps after {r['warmup']} warm-up steps",
        "",
        "| measure | value |",
        "|---|---|",
        f"| training step (forward, backward, optimizer) | {1000 * r['step_s']:.1f} ms |",
        f"| samples/s | {r['samples_per_s']:.2f} |",
        f"| peak GPU memory | {'{:.1f} GiB'.format(r['peak_memory_gib']) if r['peak_memory_gib'] is not None else 'n/a (CPU)'} |",
        f"| forward FLOPs per sample (counted) | {r['forward_tflop_per_sample']:.4g} TFLOP "
        f"(paper: {PAPER_FORWARD_TFLOP} at 8 x 518^2) |",
        f"| step time / forward-FLOP floor at {r['peak_tflops'] or '?'} TFLOP/s | "
        f"{'{:.1f}x'.format(r['floor_ratio']) if r['floor_ratio'] else 'n/a (no peak given)'} |",
        *[f"| backbone (VGGT aggregator) forward, 1 sample of {n} views | {ms:.1f} ms |"
          for n, ms in r["aggregator_ms"].items()],
    ]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs" / "full.yaml"))
    parser.add_argument("--checkpoint", default=None, help="official VGGT weights (default: random weights)")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5, help="timed backbone forwards per view count")
    parser.add_argument("--peak-tflops", type=float, default=None,
                        help="the device's dense bf16 peak (default: known for H100/H200/A100/L40S)")
    parser.add_argument("--shrink", action="store_true", help="tiny sizes: the CPU check of CI")
    parser.add_argument("--output", default=None, help="write the markdown table here")
    args = parser.parse_args()
    if args.steps < 1 or args.warmup < 0:
        parser.error("need --steps >= 1 and --warmup >= 0")
    lines = report(measure(args), args)
    print("\n".join(lines))
    if args.output:
        Path(args.output).write_text("# GPU benchmark: configs/full.yaml on one device\n\n" + "\n".join(lines) + "\n")
        print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
