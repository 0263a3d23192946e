"""Lightning's checkpoint reader, restricted to tensors: every restore of a cadrecon run loads with
``weights_only=True``, on every torch the package accepts."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO


class WeightsOnlyCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint reader with ``weights_only=True`` whatever the caller or torch's
    default says: a checkpoint that carries a pickled object is refused, its code never runs."""

    def load_checkpoint(self, path, map_location: Callable | None = None, weights_only: bool | None = None
                        ) -> dict[str, Any]:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(2, "checkpoint not found", str(path))
        return torch.load(path, map_location=map_location or "cpu", weights_only=True)
