"""What sweeping every ablation table would cost: distinct runs, GPU time, CPU time, disk.

    python benchmarks/bench_sweep.py [--out benchmarks/results/sweep.md] [--shard-models 3]

1. Plans every file of ablations/ at paper and quickstart scale (configs resolved as the sweep
   resolves them) and counts the distinct training and test configs: sweeping all tables into
   one folder runs each once (``cadrecon sweep`` reuses checkpoints and metrics by content).
2. Paper scale, per distinct run: forward FLOPs per sample from the analytic backbone count of
   ``bench_backbone.py`` (the decoder, aggregator and camera parts are < 0.1 % of it), training
   FLOPs per sample (forward + backward + the recomputed forward of gradient checkpointing; the
   backward of a frozen Linear computes only its input gradient), over the config's epochs of
   the paper's 90 % training split, plus a validation pass per epoch and the test. GPU time at
   a stated utilisation of bf16 dense peak: no GPU step time of the 1B model has been measured.
   CPU-side evaluation costs (constrained decoding, Chamfer scoring, GAD) come from the recorded
   benchmarks named below.
3. Disk: shard bytes per model measured by building ``--shard-models`` synthetic models at the
   paper's 518 px with 36 views, times 208,853 models; checkpoints from the parameter counts
   (fp32 weights of every parameter + Adam's two fp32 moments of the trainable ones; best and
   last per trained config).
4. Quickstart scale on this CPU: the backbone's measured CPU seconds per step (backbone.md),
   scaled by FLOPs to the mean view count, for each distinct training config.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
# this checkout's package (not another installed copy), and bench_backbone beside this file
sys.path[:0] = [str(ROOT), str(Path(__file__).resolve().parent)]

from bench_backbone import analytic_flops  # noqa: E402  (the one FLOP formula of the project)

from cadrecon.models.backbones import build as build_backbone  # noqa: E402
from cadrecon.sweep.ablation import load_ablation  # noqa: E402
from cadrecon.sweep.configs import fingerprint, parameter_counts  # noqa: E402
from cadrecon.sweep.plan import plan_sweep  # noqa: E402

PAPER_MODELS = 208_853
SPLITS = {"train": 0.90, "validation": 0.05, "test": 0.05}  # the paper's split
GPUS = {"A800/A100 (bf16 dense 312 TFLOP/s)": 312e12, "H100 SXM (bf16 dense 989 TFLOP/s)": 989e12}
UTILISATION = (0.40, 0.25)  # stated, not measured: typical and pessimistic model-FLOP utilisation
# Recorded CPU costs (other benchmarks of this repo, 2026-12-12, this 2-core VM):
DECODE_S = 0.0669  # constrained decoding, beam 4, per program (benchmarks/results/constrained.md)
CHAMFER_S = 0.428  # build + sample + CD per shape and worker (benchmarks/results/eval.md)
GAD_S = 0.233  # GAD on 36 frames 518^2, k = 8, CPU s per sample (benchmarks/results/eval.md)
# backbone CPU s per training step, quickstart backbone, 16 x 8 views x 112^2 (benchmarks/results/backbone.md)
QUICKSTART_STEP_CPU_S, QUICKSTART_STEP_VIEWS = 0.893, 8


def backbone_flops(config: dict[str, Any], views: int) -> dict[str, float]:
    """Forward FLOPs of one sample with ``views`` views: linear and attention parts."""
    kwargs = {k: v for k, v in (config["model"]["backbone_kwargs"] or {}).items() if k != "gradient_checkpointing"}
    with torch.device("meta"):
        model = build_backbone(config["model"]["backbone"], **kwargs)
    size = config["data"]["image_size"]
    flops = analytic_flops(model, 1, views, size, size)
    attention = sum(v for k, v in flops.items() if "attention" in k)
    return {"forward": flops["total"], "attention": attention, "linear": flops["total"] - attention}


def train_flops(config: dict[str, Any], views: int) -> float:
    """Forward + backward (+ recompute) FLOPs of one training sample."""
    flops = backbone_flops(config, views)
    trains_weights = config["model"]["finetune"] == "full"
    # input gradients: Linear x1, attention x2 (dQ, dK, dV from two products); weight gradients x1
    backward = flops["linear"] * (2 if trains_weights else 1) + 2 * flops["attention"]
    recompute = flops["forward"] if (config["model"]["backbone_kwargs"] or {}).get("gradient_checkpointing") else 0
    return flops["forward"] + backward + recompute


def mean_over_views(config: dict[str, Any], fn) -> float:
    low, high = config["data"]["train_views"]
    return sum(fn(config, s) for s in range(low, high + 1)) / (high - low + 1)  # views drawn uniformly


def distinct(scale: str, out: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, list[str]]]:
    """Sweeping every file into one folder: the training configs it trains (by the variant that
    trains each), the distinct test configs, and the variants testing each trained checkpoint."""
    ablations = [load_ablation(p) for p in sorted((ROOT / "ablations").glob("*.yaml"))]
    plan = plan_sweep(ablations, scale, out)
    fits = {s.name: s.fit_config for s in plan.steps if s.trains}
    tests = {fingerprint(s.test_config): s.test_config for s in plan.steps}
    sharing: dict[str, list[str]] = {name: [] for name in fits}
    for step in plan.steps:
        sharing[step.source].append(step.name)
    return fits, tests, sharing


def shard_bytes_per_model(models: int, size: int) -> float:
    with tempfile.TemporaryDirectory() as folder:
        subprocess.run([sys.executable, "-m", "cadrecon.cli", "data", "build", "--source", "synth", "-n", str(models),
                        "--views", "36", "--size", str(size), "--workers", "1", "--no-progress", "-o", folder],
                       check=True, capture_output=True)
        total = sum(p.stat().st_size for p in Path(folder).glob("*.tar"))
        written = sum(json.loads((Path(folder) / "manifest.json").read_text())["counts"].values())
    return total / written


def hours(seconds: float) -> str:
    return f"{seconds / 3600:,.1f} h"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "sweep.md")
    parser.add_argument("--shard-models", type=int, default=3, help="synthetic models built to measure shard size")
    options = parser.parse_args()
    torch.set_num_threads(1)
    lines: list[str] = [
        "# Cost of a paper-scale ablation sweep", "",
        f"`python benchmarks/bench_sweep.py --shard-models {options.shard_models}` on {platform.node()} "
        f"({platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}), "
        f"{datetime.date.today()}.", "",
        "No GPU step time of the 1B model has been measured (no GPU here): GPU times below are analytic FLOPs "
        f"divided by a stated utilisation ({UTILISATION[0]:.0%}, and {UTILISATION[1]:.0%} as a pessimistic case) "
        "of the bf16 dense peak.", ""]

    with tempfile.TemporaryDirectory() as folder:
        paper_fits, paper_tests, sharing = distinct("paper", Path(folder) / "paper")
        quick_fits, quick_tests, _ = distinct("quickstart", Path(folder) / "quickstart")
    n_variants = sum(len(v) for v in sharing.values())
    lines += ["## Distinct runs when every table is swept into one folder", "",
              "| scale | variants (all tables) | distinct training configs | distinct test configs |", "|---|---:|---:|---:|",
              f"| paper | {n_variants} | {len(paper_fits)} | {len(paper_tests)} |",
              f"| quickstart | {n_variants} | {len(quick_fits)} | {len(quick_tests)} |", "",
              "Variants sharing one training config at paper scale:", ""]
    lines += [f"- {name}: {', '.join(v)}" for name, v in sharing.items()]

    train_n = round(PAPER_MODELS * SPLITS["train"])
    eval_n = round(PAPER_MODELS * SPLITS["validation"])
    lines += ["", "## Paper scale: compute", "",
              f"Samples: {train_n:,} training, {eval_n:,} validation, {eval_n:,} test "
              f"({PAPER_MODELS:,} models, 90/5/5).", "",
              "| training config (the variant that trains it) | views | fine-tuning | fwd TFLOP/sample | train TFLOP/sample | epochs | "
              "train+val FLOP | " + " | ".join(f"{g} @ {UTILISATION[0]:.0%}" for g in GPUS) + " |",
              "|---|---|---|---:|---:|---:|---:|" + "---:|" * len(GPUS)]
    total_flop = 0.0
    checkpoint_bytes = 0.0
    rows = []
    for key, config in paper_fits.items():
        low, high = config["data"]["train_views"]
        epochs = config["trainer"]["max_epochs"]
        per_sample = mean_over_views(config, train_flops)
        forward = mean_over_views(config, lambda c, s: backbone_flops(c, s)["forward"])
        validation = backbone_flops(config, config["data"]["eval_views"])["forward"] * eval_n
        flop = epochs * (per_sample * train_n + validation)
        total_flop += flop
        devices = config["trainer"]["devices"]
        times = [flop / (peak * UTILISATION[0] * devices) for peak in GPUS.values()]
        label = key
        rows.append(f"| {label} | {low}..{high} | {config['model']['finetune']} | {forward / 1e12:.1f} | "
                    f"{per_sample / 1e12:.1f} | {epochs} | {flop:.2e} | " + " | ".join(hours(t) for t in times) + " |")
        counts = parameter_counts(config)
        checkpoint_bytes += 2 * (4 * counts["params_total"] + 8 * counts["params_trainable"])  # best + last
    lines += rows
    devices = next(iter(paper_fits.values()))["trainer"]["devices"]
    example = paper_fits["attention"]
    per_sample = mean_over_views(example, train_flops)
    val = backbone_flops(example, example["data"]["eval_views"])["forward"]
    flop = example["trainer"]["max_epochs"] * (per_sample * train_n + val * eval_n)
    peak = next(iter(GPUS.values()))
    lines += ["", "Arithmetic of the full model's row: forward FLOPs of S views at 518^2 are "
              f"{backbone_flops(example, 1)['forward'] / 1e12:.2f} T for S=1 and "
              f"{backbone_flops(example, 8)['forward'] / 1e12:.2f} T for S=8 (global attention grows as S^2); "
              f"LoRA training = forward + backward (Linear input gradients x1, attention x2) + the recomputed "
              f"forward of gradient checkpointing, averaged over S uniform in 2..8 = {per_sample / 1e12:.1f} T per "
              f"sample; {example['trainer']['max_epochs']} epochs x ({train_n:,} x {per_sample / 1e12:.1f} T + "
              f"{eval_n:,} validation samples x {val / 1e12:.1f} T) = {flop:.3g} FLOP; / ({devices} GPUs x "
              f"{peak / 1e12:.0f} TFLOP/s x {UTILISATION[0]:.0%}) = {hours(flop / (devices * peak * UTILISATION[0]))}."]
    test_flop = sum(backbone_flops(c, c["data"]["eval_views"])["forward"] * eval_n for c in paper_tests.values())
    lines += ["", f"Training + validation of the {len(paper_fits)} distinct configs: {total_flop:.2e} FLOP; "
              f"the {len(paper_tests)} distinct tests: {test_flop:.2e} FLOP (forward only).", "",
              f"| GPU ({devices} per run, as configs/full.yaml) | utilisation | training + validation | tests | "
              "total, one node | days |", "|---|---:|---:|---:|---:|---:|"]
    for gpu, peak in GPUS.items():
        for utilisation in UTILISATION:
            rate = peak * utilisation * devices
            total = (total_flop + test_flop) / rate
            lines.append(f"| {gpu} | {utilisation:.0%} | {hours(total_flop / rate)} | {hours(test_flop / rate)} | "
                         f"{hours(total)} | {total / 86400:.1f} |")

    decode_s = eval_n * DECODE_S
    chamfer_s = eval_n * CHAMFER_S
    gad_s = eval_n * GAD_S
    workers = next(iter(paper_fits.values()))["model"]["eval_workers"]
    lines += ["", "CPU side of evaluation (recorded CPU costs; they run beside the GPUs and add where they "
              "outlast them):", "",
              f"- constrained decoding (beam 4, {DECODE_S * 1e3:.1f} ms/program): {decode_s / 60:.0f} CPU-min per "
              f"validation or test pass, {decode_s / devices / 60:.0f} min on {devices} ranks; every epoch validates, "
              f"so {hours(decode_s / devices * next(iter(paper_fits.values()))['trainer']['max_epochs'])} per training run",
              f"- Chamfer scoring ({CHAMFER_S * 1e3:.0f} ms/shape/worker): {chamfer_s / 60:.0f} CPU-min per test, "
              f"{chamfer_s / workers / devices / 60:.0f} min with {workers} workers on each of {devices} ranks",
              f"- GAD view selection ({GAD_S * 1e3:.0f} ms/sample): {gad_s / 60:.0f} CPU-min per evaluation pass "
              "(in the loader workers); decoding the 36 PNG frames per evaluated sample is not measured here"]

    shard_518 = shard_bytes_per_model(options.shard_models, 518)
    dataset = shard_518 * PAPER_MODELS
    lines += ["", "## Paper scale: disk", "",
              f"- shards: {shard_518 / 1e6:.2f} MB per model at 518 px x 36 views (PNG, measured on "
              f"{options.shard_models} synthetic models) -> {dataset / 1e12:.2f} TB for {PAPER_MODELS:,} models "
              "(real parts, with more texture than the synthetic ones, may compress differently)",
              f"- checkpoints: {checkpoint_bytes / 1e9:.0f} GB for the {len(paper_fits)} distinct training configs "
              "(best + last each; fp32 weights of all parameters + Adam moments of the trainable ones)",
              "- logs, metrics and configs: under 1 MB per variant", ""]

    lines += ["## Quickstart scale on this CPU", "",
              "| training config (the variant that trains it) | fine-tuning | steps | views | est. backbone CPU min/run |",
              "|---|---|---:|---|---:|"]
    quick_total = 0.0
    for key, config in quick_fits.items():
        per_step = QUICKSTART_STEP_CPU_S * mean_over_views(config, lambda c, s: backbone_flops(c, s)["forward"]) / \
            backbone_flops(config, QUICKSTART_STEP_VIEWS)["forward"]
        minutes = config["trainer"]["max_steps"] * per_step / 60
        quick_total += minutes
        low, high = config["data"]["train_views"]
        lines.append(f"| {key} | {config['model']['finetune']} | {config['trainer']['max_steps']} | "
                     f"{low}..{high} | {minutes:.0f} |")
    lines += ["", f"{len(quick_fits)} training runs, about {quick_total:.0f} CPU-minutes of backbone steps "
              f"(the backbone's measured CPU s/step scaled by FLOPs; heads, data loading, validation every 5 "
              f"epochs and {len(quick_tests)} tests with solids come on top), on 2 shared cores.", ""]
    options.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
