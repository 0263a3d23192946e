"""The whole VGGT-CAD model at tiny size memorizes a few synthetic programs from their renders:
the gradient reaches every part and the heads can express real programs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cadrecon.data.batch import collate_items, sample_to_item
from cadrecon.data.reading import decode_sample, iter_split_samples
from cadrecon.metrics.suite import ProgramMetrics
from cadrecon.models.module import CadReconModule

N_PROGRAMS = 4
MAX_STEPS = 400


def _tiny_model() -> CadReconModule:
    return CadReconModule(
        backbone_kwargs=dict(img_size=56, patch_embed="conv", embed_dim=32, depth=1, num_heads=2,
                             gradient_checkpointing=False),
        finetune="full", camera_encoder_kwargs=dict(depth=1, num_heads=2),
        camera_decoder_kwargs=dict(hidden_dim=32), aggregator_kwargs=dict(channels=[32]), latent_dim=64,
        decoder_kwargs=dict(d_model=64, num_layers=2, num_heads=4, dim_feedforward=128, dropout=0.0),
        constrained_decoding=False, eval_geometry=False, lr=3e-3)


@pytest.mark.slow
def test_tiny_model_overfits_a_few_programs(tiny_shards):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    raws = list(iter_split_samples(tiny_shards, "train"))
    frames = [0, 2, 4, 6]
    items = [sample_to_item(decode_sample(raw, frames), frames, 56) for raw in raws[:N_PROGRAMS]]
    batch = collate_items(items)
    model = _tiny_model()
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)

    def accuracy() -> dict:
        model.eval()
        metrics = ProgramMetrics(geometry=False)
        with torch.no_grad():
            metrics.update(model.decode(model(batch)), batch["cad"])
        model.train()
        return {k: float(v) for k, v in metrics.compute().items()}

    model.train()
    for step in range(1, MAX_STEPS + 1):
        loss = model._losses(batch, model(batch))["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 25 == 0:
            scores = accuracy()
            if scores["acc_cmd"] == 1.0 and scores["acc_param"] >= 0.95:
                break
    assert scores["acc_cmd"] == 1.0, f"after {step} steps: {scores}"
    assert scores["acc_param"] >= 0.95, f"after {step} steps: {scores}"
    # the programs differ, so the model must read the images rather than predict one program
    assert len({np.asarray(item["cad"]).tobytes() for item in items}) == N_PROGRAMS
