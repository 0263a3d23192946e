"""The program memory and the decoder that copies from it (``model.program_memory``): retrieval
never hands a sample its own program, the memory travels with the weights and not without them,
and an untrained copying decoder writes the retrieved program."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cadrecon.cad.constrained import constrained_candidates
from cadrecon.cad.deepcad_io import pad_vector
from cadrecon.cad.synth import generate_program
from cadrecon.eval.retrieval import ViewRetrieval
from cadrecon.models.decoder import SequenceDecoder
from cadrecon.models.module import CadReconModule
from cadrecon.models.program_memory import ProgramMemory
from tests.test_camera_reach import tiny_module


def parts(n: int = 5, views: int = 6, size: int = 32) -> list[SimpleNamespace]:
    """``n`` models with distinct random views (uint8, white-ish background) and real programs."""
    rng = np.random.default_rng(0)
    return [SimpleNamespace(id=f"part/{i}", images=rng.integers(0, 256, (views, size, size, 3), dtype=np.uint8),
                            cad=generate_program(i).to_vector()) for i in range(n)]


def as_float(images: np.ndarray) -> torch.Tensor:
    """(S, H, W, 3) uint8 -> the model's (1, S, 3, H, W) float in [0, 1]."""
    return torch.from_numpy(images).permute(0, 3, 1, 2)[None].float() / 255


def test_memory_retrieves_the_matching_model_but_never_the_sample_itself() -> None:
    models = parts()
    memory = ProgramMemory(index_views=None)
    memory.build(models)
    views = as_float(models[2].images[[1, 4]])
    mask = torch.ones(1, 2, dtype=torch.bool)
    assert int(memory.nearest(views, mask)) == 2
    assert int(memory.nearest(views, mask, exclude=["part/2"])) != 2
    np.testing.assert_array_equal(memory(views, mask)[0].numpy(), pad_vector(models[2].cad))
    # the same match as the retrieval baseline's, view for view
    assert ViewRetrieval(models).nearest(models[2].images[[1, 4]]) == 2


def test_retrieval_by_command_sequence_keeps_the_similarity_order_among_programs_of_that_sequence() -> None:
    models = parts(8)
    memory = ProgramMemory(index_views=None)
    memory.build(models)
    views = as_float(models[2].images[[0, 3]])
    mask = torch.ones(1, 2, dtype=torch.bool)
    sequence = models[5].cad[:, 0]
    same = [i for i, m in enumerate(models) if len(m.cad) == len(sequence) and (m.cad[:, 0] == sequence).all()]
    found, = memory.nearest_with_commands(views, mask, [sequence], k=len(models))
    assert sorted(found) == same  # exactly the programs of that sequence (EOS-padded alike)
    order = memory.similarity(views, mask)[0]
    assert found == sorted(same, key=lambda i: -float(order[i]))
    assert memory.nearest_with_commands(views, mask, [sequence], k=1) == [found[:1]]
    assert memory.nearest_with_commands(views, mask, [np.array([0, 0, 0, 3])]) == [[]]  # no such program


def test_padded_views_do_not_vote() -> None:
    models = parts()
    memory = ProgramMemory(index_views=None)
    memory.build(models)
    views = torch.cat([as_float(models[3].images[[0]]), as_float(models[1].images[[0, 2, 5]])], dim=1)
    mask = torch.tensor([[True, False, False, False]])
    assert int(memory.nearest(views, mask)) == 3


def test_index_views_are_spread_over_the_orbit() -> None:
    memory = ProgramMemory(index_views=3)
    memory.build(parts(n=2, views=12))
    assert memory.thumbnails.shape[0] == 6
    np.testing.assert_array_equal(memory._kept_views(12), [0, 4, 8])
    with pytest.raises(ValueError, match="index_views"):
        ProgramMemory(index_views=0)


def test_the_memory_travels_with_the_weights_and_a_state_dict_without_it_leaves_it_empty() -> None:
    memory = ProgramMemory(index_views=None)
    memory.build(parts())
    restored = ProgramMemory(index_views=None)
    restored.load_state_dict(memory.state_dict())
    assert len(restored) == 5
    for name in ("thumbnails", "owners", "programs", "keys"):
        assert torch.equal(getattr(restored, name), getattr(memory, name))
    empty = ProgramMemory()
    empty.load_state_dict({}, strict=True)  # a shipped starting point carries no memory
    assert len(empty) == 0
    with pytest.raises(RuntimeError, match="empty"):
        empty.nearest(torch.rand(1, 1, 3, 8, 8), torch.ones(1, 1, dtype=torch.bool))
    partial = {k: v for k, v in memory.state_dict().items() if k != "keys"}
    with pytest.raises(RuntimeError, match="needs all of"):
        ProgramMemory().load_state_dict(partial)


def test_an_untrained_copying_decoder_writes_the_retrieved_program() -> None:
    torch.manual_seed(0)
    decoder = SequenceDecoder(latent_dim=16, d_model=32, num_layers=1, num_heads=4, dim_feedforward=64,
                              retrieved_program=True, copy_gate_init=20.0)
    program = generate_program(7).to_vector()
    logits = decoder(torch.randn(1, 16), retrieved=torch.from_numpy(pad_vector(program)).long()[None])
    decoded = constrained_candidates(logits.command_logits[0].detach().numpy(),
                                     logits.args_logits[0].detach().numpy(), beam_size=1)[0]
    np.testing.assert_array_equal(decoded, program)
    with pytest.raises(ValueError, match="retrieved program"):
        decoder(torch.randn(1, 16))
    with pytest.raises(ValueError, match="copy sigma"):
        SequenceDecoder(retrieved_program=True, copy_sigma=0.0)


def test_the_module_retrieves_others_programs_and_refuses_a_second_switch() -> None:
    models = parts(n=3)
    model = tiny_module(program_memory=True, program_memory_kwargs={"index_views": None})
    model.program_memory.build(models)
    views = torch.cat([torch.nn.functional.interpolate(as_float(m.images[:2])[0], size=56)[None] for m in models])
    cameras = torch.eye(4)[:3].expand(3, 2, 3, 4).clone()
    cameras[..., 2, 3] = 2.0
    intrinsics = torch.tensor([[50.0, 0, 28], [0, 50.0, 28], [0, 0, 1]]).expand(3, 2, 3, 3)
    mask = torch.ones(3, 2, dtype=torch.bool)
    batch = {"images": views, "extrinsics": cameras, "intrinsics": intrinsics, "view_mask": mask,
             "has_camera": mask, "id": [m.id for m in models]}
    out = model(batch)
    for row, m in enumerate(models):
        assert not torch.equal(out["retrieved"][row], torch.from_numpy(pad_vector(m.cad)).long())
    with pytest.raises(ValueError, match="program_memory"):
        CadReconModule(backbone_kwargs=dict(img_size=56, patch_embed="conv", embed_dim=32, depth=1, num_heads=2),
                       latent_dim=64, program_memory=True, decoder_kwargs={"retrieved_program": True})


@pytest.mark.slow
def test_a_fit_builds_the_memory_from_its_training_split_and_its_checkpoint_carries_it(tiny_shards, tmp_path):
    from test_train import _fit_command, _run

    from cadrecon.data.datamodule import ShardDataModule
    from cadrecon.models.loading import load_run
    from cadrecon.models.program_memory import sample_key

    _run(_fit_command(tiny_shards, tmp_path, "--model.program_memory=true"))
    run = load_run(tmp_path / "checkpoints" / "last.ckpt")
    training_ids = [s.id for s in ShardDataModule(root=str(tiny_shards)).samples("train", frames=())]
    assert len(run.module.program_memory) == len(training_ids) > 1
    assert sorted(run.module.program_memory.keys.tolist()) == sorted(sample_key(i) for i in training_ids)


def test_a_starting_point_without_a_copy_head_loads_and_anything_else_missing_is_refused(tmp_path) -> None:
    plain = tiny_module()
    path = tmp_path / "start.ckpt"
    torch.save({"state_dict": plain.state_dict()}, path)
    with_memory = tiny_module(program_memory=True, init_checkpoint=str(path))
    for name, value in plain.state_dict().items():
        assert torch.equal(with_memory.state_dict()[name], value), name
    state = {k: v for k, v in plain.state_dict().items() if not k.startswith("decoder.command_head")}
    torch.save({"state_dict": state}, path)
    with pytest.raises(ValueError, match="command_head"):
        tiny_module(program_memory=True, init_checkpoint=str(path))
