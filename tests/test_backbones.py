"""Backbones: the contract of every registered entry, VGGT state-dict compatibility, the official tiny
oracle, checkpoint loading, frame-only variant."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from cadrecon.models.backbones import BACKBONES, Backbone, build
from cadrecon.models.backbones.checkpoint import (
    CheckpointDownloadError,
    CheckpointError,
    CheckpointMismatchError,
    find_prefix,
    load_backbone_weights,
)
from cadrecon.models.backbones.rope import RotaryPositionEmbedding2D, apply_rope, grid_positions

HEADS = ("camera_head", "depth_head", "point_head", "track_head")


def read_keys(path: Path) -> list[tuple[str, tuple[int, ...]]]:
    """(key, shape) rows of a key dump (columns key, shape, numel, dtype)."""
    rows = [line.rstrip("\n").split("\t") for line in path.read_text().splitlines()[1:]]
    return [(key, tuple(int(n) for n in shape.strip("()").split(",") if n.strip())) for key, shape, *_ in rows]


def fixture_kwargs(fixtures: Path) -> dict:
    config = json.loads((fixtures / "config.json").read_text())
    kwargs = dict(config["aggregator_kwargs"])
    kwargs["patch_embed"] = {"type": "dinov2", **config["patch_embed_swap"]["kwargs"]}
    return kwargs


def fixture_state(fixtures: Path) -> dict[str, torch.Tensor]:
    return torch.load(fixtures / "aggregator_state.pt", weights_only=True)


def fixture_backbone(fixtures: Path, name: str = "vggt", **overrides) -> torch.nn.Module:
    kwargs = {**fixture_kwargs(fixtures), **overrides}
    if name == "frame":
        kwargs.pop("aa_order")
    return build(name, **kwargs)


def loaded_backbone(fixtures: Path) -> torch.nn.Module:
    model = fixture_backbone(fixtures)
    model.load_state_dict(fixture_state(fixtures), strict=True)
    return model.eval()


def relative_error(actual: torch.Tensor, expected: torch.Tensor) -> float:
    return ((actual.float() - expected).norm() / expected.norm()).item()


@pytest.fixture(scope="module")
def oracle(vggt_fixtures: Path) -> tuple[torch.Tensor, list[torch.Tensor], int]:
    images = torch.load(vggt_fixtures / "input.pt", weights_only=True)
    output = torch.load(vggt_fixtures / "output.pt", weights_only=True)
    return images, output["aggregated_tokens_list"], output["patch_start_idx"]


# ---------------------------------------------------------------- the contract of every registered backbone

# Tiny arguments of each entry (a few thousand parameters); a new entry's contract tests need its own.
TINY = {
    "vggt": dict(img_size=28, patch_embed="conv", embed_dim=16, depth=3, num_heads=2, num_register_tokens=2,
                 gradient_checkpointing=False),
    "frame": dict(img_size=28, patch_embed="conv", embed_dim=16, depth=3, num_heads=2, num_register_tokens=2,
                  gradient_checkpointing=False),
}


def tiny_backbone(name: str, **overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    return build(name, **{**TINY[name], **overrides}).eval()


def tiny_images(batch: int = 2, frames: int = 3, height: int = 28, width: int = 42) -> torch.Tensor:
    return torch.rand(batch, frames, 3, height, width, generator=torch.Generator().manual_seed(1))


def test_every_registered_backbone_has_tiny_arguments() -> None:
    assert set(TINY) == set(BACKBONES.names())


@pytest.mark.parametrize("name", BACKBONES.names())
def test_backbone_meets_the_protocol(name: str) -> None:
    model = tiny_backbone(name)
    assert isinstance(model, Backbone)
    assert model.patch_start_idx >= 1  # slot 0 is the camera's
    assert model.camera_token.shape[-1] == model.embed_dim
    assert model.output_dim % model.embed_dim == 0


@pytest.mark.parametrize("name", BACKBONES.names())
def test_backbone_output_shapes_and_patch_grid(name: str) -> None:
    model = tiny_backbone(name, output_layers=[-1])
    assert model.patch_grid(28, 42) == (28 // model.patch_size, 42 // model.patch_size)
    with pytest.raises(ValueError, match="not a multiple of the patch size"):
        model.patch_grid(28, 40)
    images = tiny_images()
    grid_h, grid_w = model.patch_grid(28, 42)
    with torch.no_grad():
        outputs, start = model(images)
    assert start == model.patch_start_idx
    assert [tuple(o.shape) for o in outputs] == [(2, 3, start + grid_h * grid_w, model.output_dim)]


@pytest.mark.parametrize("name", BACKBONES.names())
def test_backbone_camera_slot(name: str) -> None:
    """Given camera tokens (B, S, C) replace the learned camera_token, which then gets no gradient
    (the module freezes it); they reach the output; a wrong shape is named."""
    model = tiny_backbone(name, output_layers=[-1])
    images = tiny_images()
    tokens = torch.randn(2, 3, model.embed_dim, requires_grad=True)
    (given,), _ = model(images, camera_tokens=tokens)
    given.square().sum().backward()
    assert model.camera_token.grad is None and tokens.grad.abs().sum() > 0
    (own,), _ = model(images)
    own.square().sum().backward()
    assert model.camera_token.grad.abs().sum() > 0  # without camera tokens the learned one fills the slot
    assert not torch.allclose(given, own)
    with pytest.raises(ValueError, match="camera_tokens"):
        model(images, camera_tokens=torch.zeros(2, 3, model.embed_dim + 1))


@pytest.mark.parametrize("name", BACKBONES.names())
def test_backbone_output_layers(name: str) -> None:
    """None returns every layer; a list returns those layers in its order, negative from the end."""
    every = tiny_backbone(name)
    chosen = tiny_backbone(name, output_layers=[-1, 0])
    chosen.load_state_dict(every.state_dict())
    images = tiny_images()
    with torch.no_grad():
        all_layers, _ = every(images)
        last_and_first, _ = chosen(images)
    assert len(all_layers) == TINY[name]["depth"]
    assert len(last_and_first) == 2
    assert torch.equal(last_and_first[0], all_layers[-1]) and torch.equal(last_and_first[1], all_layers[0])
    with pytest.raises(ValueError, match="output_layers"):
        tiny_backbone(name, output_layers=[TINY[name]["depth"]])


# ---------------------------------------------------------------- VGGT-1B layout


def test_registry_names() -> None:
    assert {"vggt", "frame"} <= set(BACKBONES)
    with pytest.raises(KeyError, match="unknown backbone"):
        build("no-such-backbone")


def test_default_vggt_state_dict_equals_official_1b_keys(vggt_fixtures: Path) -> None:
    with torch.device("meta"):
        model = build("vggt")
    official = read_keys(vggt_fixtures / "vggt1b_aggregator_keys.tsv")
    ours = [(key, tuple(value.shape)) for key, value in model.state_dict().items()]
    assert ours == official
    assert sum(p.numel() for p in model.parameters()) == 909_112_320
    assert model.output_dim == 2048 and model.patch_start_idx == 5 and model.num_layers == 24
    assert model.patch_grid(392, 518) == (28, 37)
    assert not model.patch_embed.mask_token.requires_grad


def test_frame_backbone_has_no_global_blocks() -> None:
    with torch.device("meta"):
        model = build("frame")
    assert not hasattr(model, "global_blocks")
    assert not any(key.startswith("global_blocks") for key in model.state_dict())
    assert sum(p.numel() for p in model.parameters()) == 909_112_320 - 302_364_672
    assert model.output_dim == model.embed_dim == 1024
    with pytest.raises(TypeError, match="aa_order"):
        build("frame", aa_order=("frame", "global"))


def test_named_dinov2_patch_embeds() -> None:
    with torch.device("meta"):
        small = build("vggt", embed_dim=384, num_heads=6, depth=2, patch_embed="dinov2_vits14_reg")
        plain = build("vggt", embed_dim=384, num_heads=6, depth=2, patch_embed="dinov2_vits14")
    assert len(small.patch_embed.blocks) == 12 and small.patch_embed.register_tokens.shape == (1, 4, 384)
    assert "patch_embed.register_tokens" not in plain.state_dict()
    with pytest.raises(ValueError, match="384 wide but the backbone's embed_dim is 1024"):
        with torch.device("meta"):
            build("vggt", patch_embed="dinov2_vits14_reg")
    with pytest.raises(ValueError, match="unknown patch_embed"):
        build("vggt", patch_embed="dinov3_vitl16")


# ---------------------------------------------------------------- the official tiny oracle


def official_camera_tokens(state: dict[str, torch.Tensor], frames: int) -> torch.Tensor:
    """(1, S, C): token 0 for the first frame, token 1 for the others."""
    token = state["camera_token"]  # (1, 2, 1, C)
    return torch.cat([token[0, :1, 0], token[0, 1:, 0].expand(frames - 1, -1)])[None]


@pytest.mark.parametrize("explicit_camera_tokens", [False, True], ids=["own-token", "explicit-token"])
def test_reproduces_official_output(vggt_fixtures: Path, oracle, explicit_camera_tokens: bool) -> None:
    images, expected, patch_start_idx = oracle
    model = loaded_backbone(vggt_fixtures)
    camera = official_camera_tokens(fixture_state(vggt_fixtures), images.shape[1]) if explicit_camera_tokens else None
    with torch.no_grad():
        outputs, start = model(images, camera_tokens=camera)
    assert start == patch_start_idx == 5
    assert len(outputs) == len(expected) == 2
    for ours, official in zip(outputs, expected):
        assert ours.shape == official.shape == (1, 3, 21, 128)
        assert relative_error(ours, official) <= 1e-4


def test_camera_slot_and_first_frame_per_batch_element(vggt_fixtures: Path, oracle) -> None:
    images, expected, _ = oracle
    model = loaded_backbone(vggt_fixtures)
    with torch.no_grad():
        batched, _ = model(torch.cat([images, images]))  # frame 0 of each element gets token 0
        same_token, _ = model(images, camera_tokens=model.camera_token[:, 1, 0].expand(1, 3, -1))
    for ours, official in zip(batched, expected):
        assert relative_error(ours[0], official[0]) <= 1e-4 and relative_error(ours[1], official[0]) <= 1e-4
    assert relative_error(same_token[-1], expected[-1]) > 1e-2  # the slot's content reaches the output


def test_bf16_autocast_close_to_fp32(vggt_fixtures: Path, oracle) -> None:
    images, expected, _ = oracle
    model = loaded_backbone(vggt_fixtures)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        outputs, _ = model(images)
    for ours, official in zip(outputs, expected):
        assert torch.isfinite(ours).all()
        assert relative_error(ours, official) < 3e-2


def test_output_layers_selects_layers(vggt_fixtures: Path, oracle) -> None:
    images, expected, _ = oracle
    model = fixture_backbone(vggt_fixtures, output_layers=(-1, 0))
    model.load_state_dict(fixture_state(vggt_fixtures))
    with torch.no_grad():
        outputs, _ = model.eval()(images)
    assert len(outputs) == 2
    assert relative_error(outputs[0], expected[1]) <= 1e-4 and relative_error(outputs[1], expected[0]) <= 1e-4
    with pytest.raises(ValueError, match="output_layers"):
        fixture_backbone(vggt_fixtures, output_layers=(2,))


# ---------------------------------------------------------------- non-square inputs, RoPE


def test_non_square_positional_embedding_follows_official_interpolation(vggt_fixtures: Path) -> None:
    dino = loaded_backbone(vggt_fixtures).patch_embed
    pos = fixture_state(vggt_fixtures)["patch_embed.pos_embed"]  # (1, 1 + 4*4, C)
    assert dino.position_embedding(56, 56) is dino.pos_embed  # stored grid, square: used as is
    grid = pos[:, 1:].reshape(1, 4, 4, -1).permute(0, 3, 1, 2)
    for height, width in [(42, 70), (70, 42), (70, 70)]:
        size = (height // 14, width // 14)  # (rows, columns)
        patches = F.interpolate(grid, size=size, mode="bicubic", antialias=True)
        expected = torch.cat([pos[:, :1], patches.permute(0, 2, 3, 1).reshape(1, size[0] * size[1], -1)], 1)
        torch.testing.assert_close(dino.position_embedding(height, width), expected, rtol=0, atol=0)


def test_non_square_forward(vggt_fixtures: Path) -> None:
    model = loaded_backbone(vggt_fixtures)
    images = torch.rand(2, 3, 3, 42, 70, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        outputs, start = model(images)
    assert start == 5 and model.patch_grid(42, 70) == (3, 5)
    assert [tuple(o.shape) for o in outputs] == [(2, 3, 5 + 3 * 5, 128)] * 2
    assert all(torch.isfinite(o).all() for o in outputs)
    with pytest.raises(ValueError, match="not a multiple of the patch size 14"):
        model(torch.rand(1, 1, 3, 50, 56))


def test_bad_inputs_are_named(vggt_fixtures: Path) -> None:
    model = fixture_backbone(vggt_fixtures)
    with pytest.raises(ValueError, match=r"images must be \(B, S, 3, H, W\), got \(3, 3, 56, 56\)"):
        model(torch.rand(3, 3, 56, 56))
    with pytest.raises(TypeError, match="floating point"):
        model(torch.zeros(1, 2, 3, 56, 56, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"camera_tokens must be \(B, S, C\) = \(1, 2, 64\)"):
        model(torch.rand(1, 2, 3, 56, 56), camera_tokens=torch.zeros(1, 2, 32))


def reference_rope(tokens: torch.Tensor, positions: torch.Tensor, base: float) -> torch.Tensor:
    """Spec: y rotates channels [0, d/2), x [d/2, d); half-split pairs (i, i + d/4); freq base^(-2i/(d/2))."""
    half = tokens.shape[-1] // 2
    inv_freq = base ** -(torch.arange(0, half, 2, dtype=torch.float64) / half)
    rotated = []
    for axis in range(2):
        part = tokens[..., axis * half : (axis + 1) * half].double()
        angles = positions[:, axis, None].double() * inv_freq
        cos, sin = torch.cat([angles, angles], -1).cos(), torch.cat([angles, angles], -1).sin()
        swapped = torch.cat([-part[..., half // 2 :], part[..., : half // 2]], -1)
        rotated.append(part * cos + swapped * sin)
    return torch.cat(rotated, -1).float()


def test_rope_matches_reference() -> None:
    positions = grid_positions(3, 5, num_special=5)
    assert positions.shape == (20, 2)
    assert positions[:5].eq(0).all() and positions[5].tolist() == [1, 1] and positions[6].tolist() == [1, 2]
    tokens = torch.randn(2, 4, 20, 32, generator=torch.Generator().manual_seed(0))
    tables = RotaryPositionEmbedding2D(100)(positions, 32)
    torch.testing.assert_close(apply_rope(tokens, tables), reference_rope(tokens, positions, 100.0))
    assert torch.equal(apply_rope(tokens, tables)[..., :5, :], tokens[..., :5, :])  # identity at (0, 0)


# ---------------------------------------------------------------- conv patch embed, frame backbone


def test_conv_patch_embed(vggt_fixtures: Path) -> None:
    model = fixture_backbone(vggt_fixtures, patch_embed="conv").eval()
    reference = {k for k in fixture_state(vggt_fixtures) if not k.startswith("patch_embed.")}
    assert set(model.state_dict()) == reference | {"patch_embed.proj.weight", "patch_embed.proj.bias"}
    assert len(model.state_dict()) == 76  # the stock tiny conv aggregator's key count
    for height, width in [(56, 56), (42, 70)]:
        with torch.no_grad():
            outputs, start = model(torch.rand(1, 2, 3, height, width))
        assert [tuple(o.shape) for o in outputs] == [(1, 2, start + height * width // 196, 128)] * 2


def test_frame_backbone_encodes_views_independently(vggt_fixtures: Path) -> None:
    frame = fixture_backbone(vggt_fixtures, "frame").eval()
    report = load_backbone_weights(frame, fixture_state(vggt_fixtures), strict=False)
    assert {key.split(".")[0] for key in report.unexpected} == {"global_blocks"} and not report.missing
    images = torch.rand(1, 3, 3, 56, 56, generator=torch.Generator().manual_seed(0))
    changed = images.clone()
    changed[:, 2] = 1.0 - changed[:, 2]
    with torch.no_grad():
        (first, last), _ = frame(images)
        (_, last_changed), _ = frame(changed)
    assert last.shape == (1, 3, 21, 64) and first.shape == last.shape
    assert torch.equal(last[:, :2], last_changed[:, :2])  # no cross-view attention
    assert not torch.equal(last[:, 2], last_changed[:, 2])

    multi_view = loaded_backbone(vggt_fixtures)
    with torch.no_grad():
        (_, vggt_last), _ = multi_view(images)
        (_, vggt_changed), _ = multi_view(changed)
    assert not torch.equal(vggt_last[:, 0], vggt_changed[:, 0])  # global attention mixes views
    assert torch.equal(frame(images)[0][0], multi_view(images)[0][0][..., :64])  # layer 0 frame half shared


# ---------------------------------------------------------------- gradient checkpointing


def test_gradient_checkpointing_gives_identical_outputs_and_gradients(vggt_fixtures: Path, oracle) -> None:
    images = oracle[0]
    results = []
    for enabled in (False, True):
        model = loaded_backbone(vggt_fixtures).train()
        model.gradient_checkpointing = enabled
        calls = []
        block = model.global_blocks[0]
        block_forward = block.forward  # counted by wrapping: forward hooks do not fire on recomputation

        def counted_forward(*args, **kwargs):
            calls.append(1)
            return block_forward(*args, **kwargs)

        block.forward = counted_forward
        pixels = images.clone().requires_grad_()
        outputs, _ = model(pixels)
        sum((o * o.roll(1, -1)).sum() for o in outputs).backward()
        grads = [pixels.grad] + [p.grad for p in model.parameters() if p.requires_grad]
        results.append((outputs, grads, len(calls)))
    (plain_out, plain_grads, plain_calls), (ckpt_out, ckpt_grads, ckpt_calls) = results
    assert (plain_calls, ckpt_calls) == (1, 2)  # recomputed in backward
    assert all(torch.equal(a, b) for a, b in zip(plain_out, ckpt_out))
    assert all(torch.equal(a, b) for a, b in zip(plain_grads, ckpt_grads))


# ---------------------------------------------------------------- checkpoint loading


def test_whole_1b_model_keys_split_into_aggregator_and_heads(vggt_fixtures: Path) -> None:
    model_keys = read_keys(vggt_fixtures / "vggt1b_model_keys.tsv")
    assert len(model_keys) == 1797
    with torch.device("meta"):
        model = build("vggt")
        checkpoint = {key: torch.empty(shape) for key, shape in model_keys}  # shapes only, no memory
    assert find_prefix(checkpoint, model.state_dict()) == "aggregator."
    report = load_backbone_weights(model, checkpoint)
    assert report.prefix == "aggregator." and len(report.loaded) == 1210
    assert report.ignored_parts() == {"camera_head": 69, "depth_head": 62, "point_head": 62, "track_head": 394}
    assert not report.missing and not report.unexpected


def tiny_whole_model(vggt_fixtures: Path) -> dict[str, torch.Tensor]:
    """The fixture aggregator under "aggregator." plus VGGT-1B's head keys with stand-in tensors."""
    state = {f"aggregator.{key}": value for key, value in fixture_state(vggt_fixtures).items()}
    heads = [key for key, _ in read_keys(vggt_fixtures / "vggt1b_model_keys.tsv") if key.startswith(HEADS)]
    return {**state, **{key: torch.zeros(2) for key in heads}}


def test_loads_aggregator_part_of_whole_model_file(vggt_fixtures: Path, oracle, tmp_path: Path) -> None:
    torch.save(tiny_whole_model(vggt_fixtures), tmp_path / "model.pt")
    model = fixture_backbone(vggt_fixtures).eval()
    report = load_backbone_weights(model, tmp_path / "model.pt")
    assert report.prefix == "aggregator." and len(report.loaded) == 110
    assert report.ignored_parts() == {"camera_head": 69, "depth_head": 62, "point_head": 62, "track_head": 394}
    assert "ignored: camera_head (69), point_head (62), depth_head (62), track_head (394)" in str(report)
    images, expected, _ = oracle
    with torch.no_grad():
        outputs, _ = model(images)
    assert all(relative_error(o, e) <= 1e-4 for o, e in zip(outputs, expected))


def test_loads_lightning_checkpoint_into_meta_module(vggt_fixtures: Path, oracle, tmp_path: Path) -> None:
    state = {f"model.backbone.{key}": value for key, value in fixture_state(vggt_fixtures).items()}
    state["model.decoder.query.weight"] = torch.zeros(3, 4)
    torch.save({"state_dict": state, "epoch": 3, "global_step": 10}, tmp_path / "last.ckpt")
    with torch.device("meta"):
        model = fixture_backbone(vggt_fixtures)
    report = load_backbone_weights(model, tmp_path / "last.ckpt")
    assert report.prefix == "model.backbone." and report.ignored == ("model.decoder.query.weight",)
    assert not any(p.is_meta for p in model.parameters())
    assert not model.patch_embed.mask_token.requires_grad
    images, expected, _ = oracle
    with torch.no_grad():
        outputs, _ = model.eval()(images)
    assert all(relative_error(o, e) <= 1e-4 for o, e in zip(outputs, expected))


def test_mismatches_are_named(vggt_fixtures: Path) -> None:
    model = fixture_backbone(vggt_fixtures)
    state = fixture_state(vggt_fixtures)
    without = {k: v for k, v in state.items() if k != "frame_blocks.1.ls2.gamma"}
    with pytest.raises(CheckpointMismatchError, match=r"1 missing keys: frame_blocks\.1\.ls2\.gamma"):
        load_backbone_weights(model, without)
    report = load_backbone_weights(model, without, strict=False)
    assert report.missing == ("frame_blocks.1.ls2.gamma",)
    extra = {**state, "frame_blocks.2.ls1.gamma": torch.ones(64)}
    with pytest.raises(CheckpointMismatchError, match=r"1 unexpected keys: frame_blocks\.2\.ls1\.gamma"):
        load_backbone_weights(model, extra)
    wrong = {**state, "patch_embed.pos_embed": torch.zeros(1, 50, 64)}
    with pytest.raises(CheckpointMismatchError, match=r"patch_embed\.pos_embed \(1, 50, 64\) \(module \(1, 17, 64\)\)"):
        load_backbone_weights(model, wrong, strict=False)
    with pytest.raises(CheckpointMismatchError, match="no checkpoint key matches"):
        load_backbone_weights(model, {"something.else": torch.zeros(1)})


def test_unreadable_sources(vggt_fixtures: Path, tmp_path: Path) -> None:
    model = fixture_backbone(vggt_fixtures)
    with pytest.raises(FileNotFoundError, match="no-such.pt"):
        load_backbone_weights(model, tmp_path / "no-such.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="holds no state dict"):
        load_backbone_weights(model, tmp_path / "list.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_backbone_weights(model, tmp_path / "garbage.pt")


def test_hub_id_without_network_names_id_and_suggests_local_file(
    vggt_fixtures: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    hub_constants = pytest.importorskip("huggingface_hub.constants")
    # Offline mode makes the network unavailable here and in CI alike (no 5 GB download).
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True)
    model = fixture_backbone(vggt_fixtures)
    with pytest.raises(CheckpointDownloadError, match=r"'facebook/VGGT-1B'.*pass the local file"):
        load_backbone_weights(model, "facebook/VGGT-1B", timeout=2, cache_dir=tmp_path)
