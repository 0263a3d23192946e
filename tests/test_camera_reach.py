"""The cameras reach the program: with ``camera_rays`` the decoder's output depends on the input
cameras as much as on the pixels, where the paper's camera-slot token alone barely moves it
(the camera token meets the patch tokens only through attention scaled by LayerScale ~0.02)."""

from __future__ import annotations

import pytest
import torch

from cadrecon.models.module import CadReconModule
from tests.test_model_parts import random_cameras


def tiny_module(**kwargs) -> CadReconModule:
    torch.manual_seed(0)
    return CadReconModule(
        backbone_kwargs=dict(img_size=56, patch_embed="conv", embed_dim=32, depth=1, num_heads=2,
                             gradient_checkpointing=False),
        finetune="full", camera_encoder_kwargs=dict(depth=1, num_heads=2), camera_decoder_kwargs=dict(hidden_dim=32),
        latent_dim=64, decoder_kwargs=dict(d_model=64, num_layers=1, num_heads=4, dim_feedforward=128, dropout=0.0),
        eval_geometry=False, **kwargs)


def batch_of(images: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor) -> dict:
    batch, views = images.shape[:2]
    every_view = torch.ones(batch, views, dtype=torch.bool)
    return {"images": images, "extrinsics": extrinsics, "intrinsics": intrinsics,
            "view_mask": every_view, "has_camera": every_view}


def relative_change(model: CadReconModule, batch: dict, other: dict) -> float:
    model.eval()
    with torch.no_grad():
        a, b = model(batch)["args_logits"], model(other)["args_logits"]
    return float((a - b).norm() / a.norm())


def camera_over_image_sensitivity(model: CadReconModule) -> float:
    """How much swapping the cameras between two samples moves the argument logits, relative to
    swapping their images."""
    torch.manual_seed(1)
    images = torch.rand(2, 3, 3, 56, 56)
    extrinsics, intrinsics = random_cameras(2, 3)
    extrinsics = extrinsics.float()
    intrinsics = intrinsics.float() * torch.tensor([56 / 64, 56 / 64, 1.0])[:, None]
    batch = batch_of(images, extrinsics, intrinsics)
    swap = torch.tensor([1, 0])
    cameras_swapped = batch_of(images, extrinsics[swap], intrinsics[swap])
    images_swapped = batch_of(images[swap], extrinsics, intrinsics)
    return relative_change(model, batch, cameras_swapped) / relative_change(model, batch, images_swapped)


@pytest.mark.parametrize("aggregator", ["attention", "tokens"])
def test_camera_rays_make_the_program_depend_on_the_cameras(aggregator: str) -> None:
    with_rays = camera_over_image_sensitivity(tiny_module(aggregator=aggregator, camera_rays=True))
    token_only = camera_over_image_sensitivity(tiny_module(aggregator=aggregator, camera_rays=False))
    assert with_rays > 0.2, with_rays
    assert with_rays > 10 * token_only, (with_rays, token_only)


def test_option_combinations_that_cannot_work_are_refused() -> None:
    with pytest.raises(ValueError, match="camera_rays=true.*camera_input=false"):
        tiny_module(camera_rays=True, camera_input=False)
    with pytest.raises(ValueError, match="aggregator='tokens'.*memory_tokens=4"):
        CadReconModule(backbone_kwargs=dict(img_size=56, patch_embed="conv", embed_dim=32, depth=1, num_heads=2),
                       aggregator="tokens", decoder_kwargs=dict(d_model=64, num_heads=4, memory_tokens=4))
    with pytest.raises(ValueError, match="camera_decoder_input"):
        tiny_module(camera_decoder_input="global")


def test_the_rig_summary_is_the_look_at_point_and_distance_of_an_orbit() -> None:
    import numpy as np

    from cadrecon.models.camera_condition import plucker_rays, rig_summary
    from cadrecon.render.trajectory import HandheldOrbit
    from cadrecon.selection.gad import CameraLayout

    trajectory = HandheldOrbit(num_views=12).sample(3, (56, 56), center=(0.2, -0.1, 0.3), radius=0.7)
    extrinsics = torch.from_numpy(trajectory.extrinsics())[None]
    summary = rig_summary(extrinsics, torch.ones(1, 12, dtype=torch.bool))[0].numpy()
    np.testing.assert_allclose(summary[:3], (0.2, -0.1, 0.3), atol=1e-3)
    np.testing.assert_allclose(summary[:3], CameraLayout.from_extrinsics(trajectory.extrinsics()).target, atol=1e-4)
    np.testing.assert_allclose(summary[3], np.mean(trajectory.distance), rtol=1e-3)
    # the ray through the principal point (28, 28), the centre of cell 28 of a per-pixel grid
    # (pixel centres at integer coordinates), passes through the look-at point
    intrinsics = torch.from_numpy(trajectory.intrinsics())[None]
    assert (intrinsics[..., :2, 2] == 28).all()
    rays = plucker_rays(extrinsics, intrinsics, (56, 56), (56, 56))[0, :, 28, 28].numpy()  # (V, 6)
    direction, moment = rays[:, :3], rays[:, 3:]
    offset = np.asarray((0.2, -0.1, 0.3))
    # a point p lies on the ray (d, m) when p x d = m
    np.testing.assert_allclose(np.cross(offset, direction), moment, atol=1e-5)


def test_init_checkpoint_starts_the_whole_model_from_a_run(tmp_path) -> None:
    trained = tiny_module(aggregator="tokens", camera_rays=True)
    path = tmp_path / "model.pt"
    torch.save({"state_dict": trained.state_dict()}, path)
    started = tiny_module(aggregator="tokens", camera_rays=True, init_checkpoint=str(path))
    for (name, a), b in zip(trained.state_dict().items(), started.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="init_checkpoint .*not this model's weights"):
        tiny_module(aggregator="tokens", camera_rays=False, init_checkpoint=str(path))
    from cadrecon.models.loading import build_model

    rebuilt = build_model(dict(started.hparams))  # a rebuild never reads the starting point again
    assert rebuilt.hparams.init_checkpoint is None
