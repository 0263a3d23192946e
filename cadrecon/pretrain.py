"""``cadrecon pretrain -c configs/pretrain.yaml [--section.key=value ...]``: geometric pretraining.

LightningCLI over :class:`~cadrecon.models.pretrain.GeometricPretrainModule` and the same
:class:`~cadrecon.data.datamodule.ShardDataModule` as ``fit`` (shards built with ``--depth``);
always the ``fit`` sub-command. Resumable like ``fit`` (a rerun continues from the newest
loadable checkpoint; ``--fresh`` starts over); when training
ends the weights are written in VGGT's checkpoint layout (``export.path``, by default
``<trainer.default_root_dir>/prior.pt``), ready for ``model.backbone_checkpoint``.
"""

from __future__ import annotations

import sys

from cadrecon.models.pretrain import ExportPrior, GeometricPretrainModule
from cadrecon.train import CadReconCLI, run_lightning_cli


class PretrainCLI(CadReconCLI):
    """The fine-tuning CLI's callbacks, checkpoints chosen by validation loss, and the export."""

    def add_arguments_to_parser(self, parser) -> None:
        super().add_arguments_to_parser(parser)
        parser.add_lightning_class_args(ExportPrior, "export")
        parser.set_defaults({"checkpoint.monitor": "val/loss", "checkpoint.mode": "min"})


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "fit":  # accepted for symmetry with ``cadrecon fit``
        argv = argv[1:]
    run_lightning_cli(["fit", *argv], model_class=GeometricPretrainModule, cli_class=PretrainCLI)


if __name__ == "__main__":
    main()
