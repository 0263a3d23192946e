"""Training speed and memory of the quickstart's model path: the pooled path (the paper's
attention aggregator, LoRA, camera-slot token only) beside the geometry path (views kept
spatial, camera rays, full tuning, expected-code L1), each lever alone, in one run.

    python benchmarks/bench_geometry_path.py [--steps 20] [--batch 16] [--views 5] [--out benchmarks/results/geometry_speed.md]

Each recipe runs in a subprocess of its own (so its peak RSS is its own): the model of
configs/quickstart.yaml with the recipe's overrides, ``--steps`` optimizer steps (after 3 warm-up
steps) of forward + backward + Adam on a random batch of ``--batch`` samples x ``--views`` views at
112 px, on one thread, timed in CPU time (so a busy machine does not skew the ratios; on 2
threads a step takes about half as long). Reported: steps per CPU second, the ratio to the
pooled path, and the peak RSS.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
POOLED = {"aggregator": "attention", "aggregator_kwargs": {"channels": [64]}, "camera_rays": False,
          "camera_decoder_input": "camera_slot", "finetune": "lora",
          "losses": [{"name": "cad", "weight": 1.0, "init_args": {"args_weight": 2.0, "args_sigma": 1.0}},
                     {"name": "camera", "weight": 1.0}]}
RECIPES = {
    "pooled (the earlier quickstart)": {},
    "+ views kept spatial (tokens)": {"aggregator": "tokens", "aggregator_kwargs": {}},
    "+ camera rays": {"camera_rays": True, "camera_rays_kwargs": {"reference_frame": "world"}},
    "+ full tuning": {"finetune": "full"},
    "geometry path (configs/quickstart.yaml)": None,  # the committed config as it is
}


def model_section(overrides: dict | None) -> dict:
    section = yaml.safe_load((REPO / "configs" / "quickstart.yaml").read_text())["model"]
    if overrides is None:
        return section
    section.update(POOLED)
    section.update(overrides)
    return section


def run_one(section: dict, steps: int, batch: int, views: int) -> dict:
    import torch

    from cadrecon.cad.constants import MAX_TOTAL_LEN
    from cadrecon.models.module import CadReconModule

    torch.set_num_threads(1)
    torch.manual_seed(0)
    section = {**section, "backbone_checkpoint": None}  # speed does not depend on the weights
    model = CadReconModule(**section).train()
    extrinsics = torch.eye(3, 4).repeat(batch, views, 1, 1)
    extrinsics[..., 2, 3] = 2.0  # cameras 2 units in front of the origin
    intrinsics = torch.tensor([[144.0, 0, 56], [0, 144.0, 56], [0, 0, 1]]).repeat(batch, views, 1, 1)
    cad = torch.full((batch, MAX_TOTAL_LEN, 17), -1, dtype=torch.long)
    cad[..., 0] = 3  # EOS rows
    cad[:, 0, 0], cad[:, 1, 0] = 4, 0  # SOL, a line ...
    cad[:, 1, 1:3] = 100
    data = {"images": torch.rand(batch, views, 3, 112, 112), "extrinsics": extrinsics, "intrinsics": intrinsics,
            "view_mask": torch.ones(batch, views, dtype=torch.bool),
            "has_camera": torch.ones(batch, views, dtype=torch.bool), "cad": cad}
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        loss = model._losses(data, model(data))["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    for _ in range(3):
        step()
    # CPU time of one thread: the work a step costs, whatever else the machine runs meanwhile
    start = time.process_time()
    for _ in range(steps):
        step()
    elapsed = time.process_time() - start
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return {"steps_per_s": steps / elapsed, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "trainable": trainable}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--views", type=int, default=5, help="views per sample (the quickstart draws 2..8)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)  # a subprocess's recipe (JSON)
    options = parser.parse_args(argv)
    if options.one is not None:
        print(json.dumps(run_one(json.loads(options.one), options.steps, options.batch, options.views)))
        return
    rows = []
    for name, overrides in RECIPES.items():
        section = model_section(overrides)
        out = subprocess.run([sys.executable, __file__, "--one", json.dumps(section), "--steps", str(options.steps),
                              "--batch", str(options.batch), "--views", str(options.views)],
                             capture_output=True, text=True, check=True)
        rows.append((name, json.loads(out.stdout.strip().splitlines()[-1])))
        print(name, rows[-1][1], file=sys.stderr, flush=True)
    reference = rows[0][1]["steps_per_s"]
    lines = [f"{datetime.date.today()}, {platform.processor() or platform.machine()}, "
             f"`python benchmarks/bench_geometry_path.py --steps {options.steps} --batch {options.batch} "
             f"--views {options.views}` (one thread, CPU time; batch {options.batch} x {options.views} views of 112 px)", "",
             "| recipe | trainable parameters | steps per CPU s | x pooled | peak RSS (MB) |", "|---|---:|---:|---:|---:|"]
    for name, row in rows:
        lines.append(f"| {name} | {row['trainable']:,} | {row['steps_per_s']:.2f} | "
                     f"{row['steps_per_s'] / reference:.2f} | {row['peak_rss_mb']:.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if options.out:
        Path(options.out).write_text(text)


if __name__ == "__main__":
    main()
