"""Training never saves a bad step: a non-finite loss stops ``fit`` before the optimizer step,
and the checkpoints written before it stay finite."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from test_model_overfit import _tiny_model

from cadrecon.data.datamodule import ShardDataModule
from cadrecon.models.module import NonFiniteLossError


class PoisonAtStep:
    """A callback that writes NaN into one weight before training step ``step`` (as a NaN in the
    data or an overflow would reach it)."""

    @staticmethod
    def make(step: int):
        import lightning.pytorch as pl

        class Poison(pl.Callback):
            def on_train_batch_start(self, trainer, module, batch, batch_idx):
                if trainer.global_step == step:
                    with torch.no_grad():
                        next(p for p in module.parameters() if p.requires_grad).fill_(float("nan"))

        return Poison()


def test_non_finite_loss_stops_training_and_keeps_the_good_checkpoint(tiny_shards: Path, tmp_path: Path) -> None:
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import ModelCheckpoint

    torch.manual_seed(0)
    data = ShardDataModule(str(tiny_shards), batch_size=2, image_size=56, train_views=(2, 2), eval_views=2,
                           selection="uniform", shuffle_buffer=2)
    checkpoints = ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=1, save_last=True, save_top_k=0)
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=4, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                         callbacks=[checkpoints, PoisonAtStep.make(2)])
    with pytest.raises(NonFiniteLossError, match="non-finite training loss at step 2"):
        trainer.fit(_tiny_model("pooled"), datamodule=data)
    saved = torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == 2  # the last good step
    assert all(torch.isfinite(t).all() for t in saved["state_dict"].values() if t.is_floating_point())
