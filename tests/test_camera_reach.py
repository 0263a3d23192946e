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
