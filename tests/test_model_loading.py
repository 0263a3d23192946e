"""``cadrecon.models.loading``: one rebuild of a trained model, never reading a backbone checkpoint,
and a checkpoint round trip that hands back the run's weights and settings or names what is wrong."""

from __future__ import annotations

import pytest
import torch

from cadrecon.models.loading import REBUILD, RunLoadError, build_model, load_run
from cadrecon.reconstruct.checkpoint import load_model
from cadrecon.reconstruct.errors import ReconstructError

# a model section as a run's config holds it, naming a backbone checkpoint that does not exist
SECTION = dict(
    backbone_kwargs=dict(img_size=28, patch_embed="conv", embed_dim=16, depth=1, num_heads=2,
                         gradient_checkpointing=False),
    backbone_checkpoint="/nonexistent/vggt/model.pt",
    finetune="full", camera_encoder_kwargs=dict(depth=1, num_heads=2),
    camera_decoder_kwargs=dict(hidden_dim=16), aggregator_kwargs=dict(channels=[16]), latent_dim=32,
    decoder_kwargs=dict(d_model=32, num_layers=1, num_heads=2, dim_feedforward=32, dropout=0.0),
    constrained_decoding=False, eval_geometry=False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A saved run: a checkpoint as Lightning writes it (hyper_parameters with Lightning's private
    keys, state_dict, data settings, step)."""
    torch.manual_seed(0)
    model = build_model(SECTION)
    path = tmp_path_factory.mktemp("run") / "last.ckpt"
    torch.save({"state_dict": model.state_dict(), "global_step": 7,
                "hyper_parameters": {**SECTION, "_instantiator": "lightning.pytorch.cli.instantiate_module"},
                "datamodule_hyper_parameters": {"image_size": 28, "eval_views": 3}}, path)
    return model, path


def test_build_model_never_reads_the_backbone_checkpoint():
    model = build_model(SECTION)  # the named file does not exist: reading it would fail
    assert model.hparams["backbone_checkpoint"] is None
    with torch.device("meta"):  # parameters counted without memory, as the sweep does
        assert build_model(SECTION, constrained_decoding=True).hparams["constrained_decoding"] is True
    # an override cannot bring the backbone checkpoint back
    assert build_model(SECTION, backbone_checkpoint="vggt").hparams["backbone_checkpoint"] is None
    assert set(REBUILD) == {"backbone_checkpoint", "init_checkpoint"}


def test_load_run_restores_the_weights_and_hands_back_the_settings(trained):
    model, path = trained
    run = load_run(path, constrained_decoding=True)
    saved, loaded = model.state_dict(), run.module.state_dict()
    assert saved.keys() == loaded.keys() and all(torch.equal(saved[k], loaded[k]) for k in saved)
    assert run.module.hparams["backbone_checkpoint"] is None and run.module.hparams["constrained_decoding"] is True
    assert run.data == {"image_size": 28, "eval_views": 3} and run.global_step == 7 and run.path == path
    assert run.hyper_parameters["backbone_checkpoint"] == SECTION["backbone_checkpoint"]  # as saved


def test_load_run_names_what_is_wrong(trained, tmp_path):
    model, path = trained
    good = torch.load(path, weights_only=True)
    fewer = tmp_path / "fewer.ckpt"
    torch.save({**good, "state_dict": dict(list(good["state_dict"].items())[1:])}, fewer)
    other = tmp_path / "other.ckpt"
    torch.save({**good, "hyper_parameters": {**good["hyper_parameters"], "depth_of_field": 3}}, other)
    cases = [(tmp_path / "missing.ckpt", r"missing\.ckpt: no such file"),
             (fewer, r"fewer\.ckpt: state_dict does not match .* 1 missing \(first: "),
             (other, r"\['depth_of_field'\] are not arguments of CadReconModule")]
    for bad, message in cases:
        with pytest.raises(RunLoadError, match=message):
            load_run(bad)
        with pytest.raises(ReconstructError, match=message):  # reconstruct's error type, the same message
            load_model(str(bad), "cpu")


def test_reconstruct_loads_through_load_run(trained):
    _, path = trained
    loaded = load_model(str(path), "cpu")
    assert loaded.image_size == 28 and loaded.eval_views == 3 and loaded.global_step == 7
    assert loaded.module.hparams["constrained_decoding"] is True and not loaded.module.training
