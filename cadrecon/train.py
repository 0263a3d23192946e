"""``cadrecon fit | validate | test | predict``: LightningCLI over the model and the shards.

The YAML sections are ``model`` (:class:`~cadrecon.models.module.CadReconModule`), ``data``
(:class:`~cadrecon.data.datamodule.ShardDataModule`) and ``trainer``; any key can be overridden
on the command line (``--model.aggregator=mean``), which is how every ablation is expressed.
"""

from __future__ import annotations

import os
import random
import sys
from typing import Any, Dict, List

import numpy as np
import torch
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI

from cadrecon.data.datamodule import ShardDataModule
from cadrecon.models.module import CadReconModule


class ExactResume(Callback):
    """Store the RNG states in every checkpoint and restore them on resume.

    Together with the data stream's own position (``ShardDataModule.state_dict``), a resumed
    run draws the same views and the same dropout masks as one that was never interrupted.
    """

    def state_dict(self) -> Dict[str, Any]:
        # numpy's key array is stored as a list: checkpoints must load with weights_only=True,
        # which refuses numpy objects.
        name, key, position, has_gauss, cached_gaussian = np.random.get_state()
        state = {"python": random.getstate(), "numpy": [name, key.tolist(), position, has_gauss, cached_gaussian],
                 "torch": torch.get_rng_state()}
        if torch.cuda.is_available():
            state["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        random.setstate(state_dict["python"])
        name, key, position, has_gauss, cached_gaussian = state_dict["numpy"]
        np.random.set_state((name, np.asarray(key, dtype=np.uint32), position, has_gauss, cached_gaussian))
        torch.set_rng_state(state_dict["torch"])
        if "cuda" in state_dict and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state_dict["cuda"])


class CadReconCLI(LightningCLI):
    """LightningCLI with the callbacks every run needs, configurable under their own keys."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_lightning_class_args(ExactResume, "exact_resume")
        parser.add_lightning_class_args(ModelCheckpoint, "checkpoint")
        parser.set_defaults({
            "checkpoint.monitor": "val/acc_cmd", "checkpoint.mode": "max",
            "checkpoint.filename": "best", "checkpoint.save_last": True,
        })


def run_lightning_cli(argv: List[str], run: bool = True, model_class: type = CadReconModule,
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
