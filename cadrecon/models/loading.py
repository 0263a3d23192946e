"""Rebuilding a trained model: a run's ``model`` section, or a ``cadrecon fit`` checkpoint, ->
:class:`~cadrecon.models.module.CadReconModule`.

The one rule of every rebuild (:data:`REBUILD`): ``backbone_checkpoint`` and ``init_checkpoint``
(the weights a run started from) are dropped. A rebuilt model's weights come from the run's own
checkpoint (or are not needed at all, as when its parameters are counted on the meta device), so
a rebuild never reads a backbone checkpoint or a starting point and never downloads one.

What :func:`load_run` reads from a checkpoint (``torch.load(weights_only=True)``: tensors and
plain containers only): ``hyper_parameters``, the arguments of ``CadReconModule``, which rebuild
the model; ``state_dict``, loaded strictly (a checkpoint of another architecture fails, naming
keys); ``datamodule_hyper_parameters`` and ``global_step``, handed back as they are.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Set on every rebuild, whatever the run's config says (module doc).
REBUILD: dict[str, Any] = {"backbone_checkpoint": None, "init_checkpoint": None}


class RunLoadError(ValueError):
    """A checkpoint that does not rebuild a model; the message names the file and what is wrong."""


def build_model(model_section: Mapping[str, Any], **overrides: Any):
    """The ``CadReconModule`` of a run's ``model`` section (its resolved config, or a checkpoint's
    ``hyper_parameters``), with ``overrides`` on top and :data:`REBUILD` over both."""
    from cadrecon.models.module import CadReconModule

    return CadReconModule(**{**model_section, **overrides, **REBUILD})


@dataclass
class TrainedRun:
    module: Any  # CadReconModule with the run's weights, on the CPU, in training mode as built
    path: Path
    hyper_parameters: dict[str, Any]
    data: dict[str, Any] = field(default_factory=dict)  # datamodule_hyper_parameters; {} without a DataModule
    global_step: int | None = None


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A Lightning checkpoint with the model's ``hyper_parameters``, read by the one checkpoint
    reader (:func:`cadrecon.models.checkpoint_io.read_checkpoint_file`: weights only, finite)."""
    from cadrecon.models.checkpoint_io import CheckpointFileError, read_checkpoint_file

    path = Path(path)
    try:
        checkpoint = read_checkpoint_file(path)
    except CheckpointFileError as exc:
        raise RunLoadError(str(exc)) from None
    if not isinstance(checkpoint.get("hyper_parameters"), dict):
        raise RunLoadError(f"checkpoint {path}: lacks the model's 'hyper_parameters' (saved without "
                           f"save_hyperparameters?), so the model cannot be rebuilt")
    return checkpoint


def _module_arguments(path: Path, hyper_parameters: Mapping[str, Any]) -> dict[str, Any]:
    from cadrecon.models.module import CadReconModule

    accepted = set(inspect.signature(CadReconModule.__init__).parameters) - {"self"}
    # Lightning adds private keys (``_instantiator``, ``_class_path``) beside the arguments.
    arguments = {k: v for k, v in hyper_parameters.items() if not k.startswith("_")}
    unknown = sorted(set(arguments) - accepted)
    if unknown:
        raise RunLoadError(f"checkpoint {path}: hyper_parameters {unknown} are not arguments of "
                           f"CadReconModule (a checkpoint of another model?)")
    return arguments


def load_run(checkpoint: str | Path, **overrides: Any) -> TrainedRun:
    """The model of a ``cadrecon fit`` checkpoint, rebuilt by :func:`build_model` from its
    ``hyper_parameters`` (``overrides`` on top) and loaded with its ``state_dict``; raises
    :class:`RunLoadError` naming the file for anything that does not fit."""
    import torch

    from cadrecon.models.checkpoint_io import data_sized_prefixes, state_dict_mismatch

    path = Path(checkpoint)
    saved = read_checkpoint(path)
    hyper_parameters = saved["hyper_parameters"]
    arguments = _module_arguments(path, hyper_parameters)
    try:
        module = build_model(arguments, **overrides)
    except (TypeError, ValueError, KeyError) as exc:
        raise RunLoadError(f"checkpoint {checkpoint}: its hyper_parameters do not build the model ({exc})") from exc
    state = saved["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise RunLoadError(f"checkpoint {checkpoint}: 'state_dict' is not a mapping of names to tensors")
    mismatch = state_dict_mismatch(module.state_dict(), state, data_sized_prefixes(module))
    if mismatch:
        raise RunLoadError(f"checkpoint {checkpoint}: state_dict does not match the model its hyper_parameters "
                           f"describe: {mismatch} (the weights of another model)")
    module.load_state_dict(state, strict=True)
    return TrainedRun(module=module, path=path, hyper_parameters=hyper_parameters,
                      data=saved.get("datamodule_hyper_parameters") or {}, global_step=saved.get("global_step"))
