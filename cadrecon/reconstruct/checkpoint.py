"""A Lightning checkpoint of ``cadrecon fit`` -> the model, ready to predict, and its data settings.

The model is rebuilt and loaded by :func:`cadrecon.models.loading.load_run` (``torch.load(weights_only=True)``,
its ``hyper_parameters`` rebuilding :class:`~cadrecon.models.module.CadReconModule` without the
backbone checkpoint, its ``state_dict`` loaded strictly), with ``constrained_decoding`` forced on.
Beside it this module reads

* ``datamodule_hyper_parameters`` (when the run had a DataModule): the view size, the number of
  evaluation views, the selection policy's arguments and whether cameras were given in training.
  Without it the view size is the backbone's ``img_size``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cadrecon.reconstruct.errors import ReconstructError

PATCH_SIZE = 14
DEFAULT_EVAL_VIEWS = 8  # the paper's test setting, for checkpoints without data settings
# Set whatever the checkpoint says: reconstruction always decodes with the grammar (and, as every
# rebuild, never reads a backbone checkpoint: cadrecon.models.loading).
OVERRIDES = {"constrained_decoding": True}


@dataclass
class LoadedModel:
    module: Any  # CadReconModule in eval mode on ``device``
    path: str
    device: str
    image_size: int
    eval_views: int
    selection_kwargs: dict[str, Any] = field(default_factory=dict)
    trained_with_cameras: bool = True  # data.use_cameras of the training run
    global_step: int | None = None

    @property
    def camera_input(self) -> bool:
        """The model has a camera encoder (``camera_input``)."""
        return self.module.camera_encoder is not None


def resolve_device(device: str) -> str:
    """``auto`` -> cuda when available, else cpu; ``cuda`` without a GPU is an error."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise ReconstructError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ReconstructError(f"--device {device}: no CUDA GPU is available here (use --device cpu)")
    return device


def _image_size(path: Path, hyper_parameters: dict[str, Any], data: dict[str, Any]) -> int:
    size = data.get("image_size")
    if size is None:
        size = (hyper_parameters.get("backbone_kwargs") or {}).get("img_size")
    if size is None:
        raise ReconstructError(f"checkpoint {path}: neither its data settings nor backbone_kwargs give the "
                               f"image size the model was trained at")
    if isinstance(size, bool) or not isinstance(size, int) or size <= 0 or size % PATCH_SIZE:
        raise ReconstructError(f"checkpoint {path}: image size {size!r} is not a positive multiple of {PATCH_SIZE}")
    return size


def load_model(path: str, device: str = "auto") -> LoadedModel:
    """Rebuild and load the model of a ``cadrecon fit`` checkpoint (module doc)."""
    from cadrecon.models.loading import RunLoadError, load_run

    device = resolve_device(device)  # an option's value first: nothing is built for a wrong one
    try:
        run = load_run(path, **OVERRIDES)
    except RunLoadError as exc:
        raise ReconstructError(str(exc)) from exc
    image_size = _image_size(Path(path), run.hyper_parameters, run.data)
    module = run.module
    module.eval().to(device)

    data = run.data
    eval_views = data.get("eval_views", DEFAULT_EVAL_VIEWS)
    if isinstance(eval_views, bool) or not isinstance(eval_views, int) or eval_views < 1:
        raise ReconstructError(f"checkpoint {path}: eval_views {eval_views!r} is not a positive integer")
    selection = data.get("selection", "gad")
    selection_kwargs = dict(data.get("selection_kwargs") or {}) if selection == "gad" else {}
    return LoadedModel(module=module, path=str(path), device=device, image_size=image_size, eval_views=eval_views,
                       selection_kwargs=selection_kwargs, trained_with_cameras=bool(data.get("use_cameras", True)),
                       global_step=run.global_step)
