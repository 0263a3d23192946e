"""A Lightning checkpoint of ``cadrecon fit`` -> the model, ready to predict, and its data settings.

What is read (``torch.load(weights_only=True)``: tensors and plain containers only):

* ``hyper_parameters``: the arguments of :class:`~cadrecon.models.module.CadReconModule`, which is
  rebuilt from them (``backbone_checkpoint`` dropped: the weights are in the checkpoint, and no
  hub download happens; ``constrained_decoding`` forced on);
* ``state_dict``: loaded strictly, so a checkpoint of another architecture fails here, naming keys;
* ``datamodule_hyper_parameters`` (when the run had a DataModule): the view size, the number of
  evaluation views, the selection policy's arguments and whether cameras were given in training.
  Without it the view size is the backbone's ``img_size``.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cadrecon.reconstruct.errors import ReconstructError

PATCH_SIZE = 14
DEFAULT_EVAL_VIEWS = 8  # the paper's test setting, for checkpoints without data settings
# Set whatever the checkpoint says: the weights come with it, and reconstruction always decodes
# with the grammar.
OVERRIDES = {"backbone_checkpoint": None, "constrained_decoding": True}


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


def _read(path: Path) -> dict[str, Any]:
    import torch

    if not path.exists():
        raise ReconstructError(f"checkpoint {path}: no such file")
    if not path.is_file():
        raise ReconstructError(f"checkpoint {path}: not a file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch.load raises anything from KeyError to EOFError on non-checkpoints
        refused = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if refused:
            raise ReconstructError(f"checkpoint {path}: holds a {refused.group(1)} object, which "
                                   f"torch.load(weights_only=True) refuses; only tensors and plain containers "
                                   f"are accepted") from exc
        raise ReconstructError(f"checkpoint {path}: not a PyTorch checkpoint ({type(exc).__name__})") from exc
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        found = [str(k) for k in checkpoint][:6] if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise ReconstructError(f"checkpoint {path}: not a Lightning checkpoint (no 'state_dict'; found {found})")
    if not isinstance(checkpoint.get("hyper_parameters"), dict):
        raise ReconstructError(f"checkpoint {path}: lacks the model's 'hyper_parameters' (saved without "
                               f"save_hyperparameters?), so the model cannot be rebuilt")
    return checkpoint


def _module_arguments(path: Path, hyper_parameters: dict[str, Any]) -> dict[str, Any]:
    from cadrecon.models.module import CadReconModule

    accepted = set(inspect.signature(CadReconModule.__init__).parameters) - {"self"}
    # Lightning adds private keys (``_instantiator``, ``_class_path``) beside the arguments.
    arguments = {k: v for k, v in hyper_parameters.items() if not k.startswith("_")}
    unknown = sorted(set(arguments) - accepted)
    if unknown:
        raise ReconstructError(f"checkpoint {path}: hyper_parameters {unknown} are not arguments of "
                               f"CadReconModule (a checkpoint of another model?)")
    return {**arguments, **OVERRIDES}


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
    import torch

    from cadrecon.models.module import CadReconModule

    location = Path(path)
    checkpoint = _read(location)
    hyper_parameters = checkpoint["hyper_parameters"]
    data = checkpoint.get("datamodule_hyper_parameters") or {}
    arguments = _module_arguments(location, hyper_parameters)
    image_size = _image_size(location, hyper_parameters, data)
    device = resolve_device(device)
    try:
        module = CadReconModule(**arguments)
    except (TypeError, ValueError, KeyError) as exc:
        raise ReconstructError(f"checkpoint {path}: its hyper_parameters do not build the model ({exc})") from exc
    state = checkpoint["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ReconstructError(f"checkpoint {path}: 'state_dict' is not a mapping of names to tensors")
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    reshaped = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or reshaped:
        parts = [f"{len(names)} {what} (first: {names[0]})" for what, names in
                 (("missing", missing), ("unexpected", unexpected), ("of another shape", reshaped)) if names]
        raise ReconstructError(f"checkpoint {path}: state_dict does not match the model its hyper_parameters "
                               f"describe: {'; '.join(parts)} keys")
    module.load_state_dict(state, strict=True)
    module.eval().to(device)

    eval_views = data.get("eval_views", DEFAULT_EVAL_VIEWS)
    if isinstance(eval_views, bool) or not isinstance(eval_views, int) or eval_views < 1:
        raise ReconstructError(f"checkpoint {path}: eval_views {eval_views!r} is not a positive integer")
    selection = data.get("selection", "gad")
    selection_kwargs = dict(data.get("selection_kwargs") or {}) if selection == "gad" else {}
    return LoadedModel(module=module, path=str(path), device=device, image_size=image_size, eval_views=eval_views,
                       selection_kwargs=selection_kwargs, trained_with_cameras=bool(data.get("use_cameras", True)),
                       global_step=checkpoint.get("global_step"))
