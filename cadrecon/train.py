"""``cadrecon fit | validate | test | predict``: LightningCLI over the model and the shards.

The YAML sections are ``model`` (:class:`~cadrecon.models.module.CadReconModule`), ``data``
(:class:`~cadrecon.data.datamodule.ShardDataModule`) and ``trainer``; any key can be overridden
on the command line (``--model.aggregator=mean``), which is how every ablation is expressed.

Checkpoints are written to ``checkpoint.dirpath`` (default ``<trainer.default_root_dir>/checkpoints``)
and every restore (``--ckpt_path``, the quickstart, the report gallery) reads them with
``torch.load(weights_only=True)``: tensors and plain containers only, never code. ``fit`` without
``--ckpt_path`` resumes from the newest loadable checkpoint in that folder, skipping a truncated
one with a warning; ``--fresh`` starts from step 0 instead (the earlier checkpoints stay, the
new run's are named ``last-v1.ckpt``, ... by Lightning, and a later rerun resumes from those).
"""

from __future__ import annotations

import logging
import os
import random
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jsonargparse import ActionYesNo
from lightning.pytorch import Callback, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI

from cadrecon.data.datamodule import ShardDataModule
from cadrecon.models.checkpoint_io import WeightsOnlyCheckpointIO
from cadrecon.models.module import CadReconModule

log = logging.getLogger(__name__)


class ExactResume(Callback):
    """Store the RNG states in every checkpoint and restore them on resume.

    Together with the data stream's own position (``ShardDataModule.state_dict``), a resumed
    run draws the same views and the same dropout masks as one that was never interrupted.
    """

    def state_dict(self) -> dict[str, Any]:
        # numpy's key array is stored as a list: checkpoints must load with weights_only=True,
        # which refuses numpy objects.
        name, key, position, has_gauss, cached_gaussian = np.random.get_state()
        state = {"python": random.getstate(), "numpy": [name, key.tolist(), position, has_gauss, cached_gaussian],
                 "torch": torch.get_rng_state()}
        if torch.cuda.is_available():
            state["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        random.setstate(state_dict["python"])
        name, key, position, has_gauss, cached_gaussian = state_dict["numpy"]
        np.random.set_state((name, np.asarray(key, dtype=np.uint32), position, has_gauss, cached_gaussian))
        torch.set_rng_state(state_dict["torch"])
        if "cuda" in state_dict and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state_dict["cuda"])


def newest_loadable_checkpoint(folder: Path) -> Path | None:
    """The most recently written ``*.ckpt`` of ``folder`` that loads (weights_only, tensors
    memory-mapped: cheap); a truncated or unreadable one is skipped with a warning."""
    candidates = sorted(folder.glob("*.ckpt"), key=lambda p: (p.stat().st_mtime, p.name == "last.ckpt"), reverse=True)
    for path in candidates:
        try:
            checkpoint = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            if isinstance(checkpoint, dict) and "state_dict" in checkpoint:
                return path
            reason = "not a Lightning checkpoint (no 'state_dict')"
        except Exception as error:  # noqa: BLE001 - torch.load raises anything from EOFError to RuntimeError
            reason = f"{type(error).__name__}: {str(error).split('. ')[0]}"  # torch adds paragraphs of advice
        log.warning("not resuming from %s: it does not load (%s); trying an older checkpoint", path, reason)
    return None


def resume_checkpoint(trainer: Trainer) -> str | None:
    """What ``fit`` resumes from: the newest loadable checkpoint of the run's checkpoint folder."""
    folder = Path(trainer.checkpoint_callback.dirpath)
    found = newest_loadable_checkpoint(folder) if folder.is_dir() else None
    if found is not None:
        log.info("resuming from %s (pass --fresh to start from step 0)", found)
    return None if found is None else str(found)


class CadReconCLI(LightningCLI):
    """LightningCLI with the callbacks every run needs, configurable under their own keys, and
    the checkpoint policy of the module doc."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_lightning_class_args(ExactResume, "exact_resume")
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({
            "checkpoint.monitor": "val/acc_cmd", "checkpoint.mode": "max",
            "checkpoint.filename": "best", "checkpoint.save_last": True,
        })
        parser.add_argument("--fresh", action=ActionYesNo, default=False,
                            help="fit: start from step 0 even where the checkpoint folder holds checkpoints "
                                 "(default: resume from the newest loadable one)")

    def instantiate_trainer(self, **kwargs: Any) -> Trainer:
        trainer = super().instantiate_trainer(**kwargs)
        # Every restore goes through the strategy's CheckpointIO: ours loads weights only.
        trainer.strategy.checkpoint_io = WeightsOnlyCheckpointIO()
        checkpoints = trainer.checkpoint_callback
        if checkpoints.dirpath is None:
            # one folder per run, not one per logger version: a rerun finds what the last run saved
            checkpoints.dirpath = os.path.realpath(os.path.join(trainer.default_root_dir, "checkpoints"))
        return trainer

    def fit(self, model, ckpt_path: str | None = None, **kwargs: Any) -> None:
        """``trainer.fit``, resuming by default (module doc)."""
        # .get: a subclass that builds its own parser (without --fresh) resumes always
        if ckpt_path is None and not self.config[self.subcommand].get("fresh", False):
            ckpt_path = resume_checkpoint(self.trainer)
        self.trainer.fit(model, ckpt_path=ckpt_path, **kwargs)


def run_lightning_cli(argv: list[str], run: bool = True, model_class: type = CadReconModule,
                      cli_class: type = CadReconCLI) -> LightningCLI:
    """Parse ``argv`` (``fit -c X.yaml ...``, or without the sub-command when ``run`` is False)
    and run it; returns the CLI with its model, datamodule and trainer."""
    # wandb stays offline unless the user configured it (WANDB_MODE / WANDB_API_KEY).
    os.environ.setdefault("WANDB_MODE", "offline")
    # LightningCLI reads sys.argv (and DDP re-launches the script with it), so a programmatic
    # call (the quickstart) presents its arguments there too.
    saved, sys.argv = sys.argv, [sys.argv[0], *argv]
    try:
        return cli_class(
            model_class,
            ShardDataModule,
            run=run,
            seed_everything_default=0,
            save_config_kwargs={"overwrite": True},
        )
    finally:
        sys.argv = saved
