"""Nearest-neighbour retrieval, the baseline a learned model must beat to have learned more than a lookup.

For each test model, the training program whose views look most like the test views:

* embedding: each view as a 28 x 28 grayscale thumbnail (area-averaged, inverted so the white
  background is 0), L2-normalised; pixels, not a learned feature, so the baseline owes nothing
  to any trained network;
* distance of a test model (its S input views, the ones the model is shown) to a training model
  (all its stored views, an orbit around it): for each test view the most similar training view
  (cosine), averaged over the test views. Orbits start at random azimuths, so matching each test
  view to its best view of the training orbit makes the score independent of where either
  orbit started.

The thumbnail and the match are :mod:`cadrecon.models.program_memory`'s, the memory a model can
retrieve from (``model.program_memory``), so the baseline and the model's retrieval are one
lookup; the baseline keeps every stored view in float.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cadrecon.models.program_memory import THUMBNAIL, model_similarity, view_thumbnails


def view_embeddings(images: np.ndarray | torch.Tensor, size: int = THUMBNAIL) -> torch.Tensor:
    """(V, H, W, 3) uint8 views -> (V, size * size) unit-norm thumbnails (module doc)."""
    return F.normalize(view_thumbnails(images, size), dim=1)


class ViewRetrieval:
    """Training views indexed once; :meth:`nearest` returns the closest training model's program."""

    def __init__(self, samples: Iterable[Any], size: int = THUMBNAIL) -> None:
        self.size = size
        embeddings, owners, self.programs, self.ids = [], [], [], []
        for index, sample in enumerate(samples):
            embeddings.append(view_embeddings(sample.images, size))
            owners.append(torch.full((len(sample.images),), index, dtype=torch.int64))
            self.programs.append(np.asarray(sample.cad))
            self.ids.append(sample.id)
        if not embeddings:
            raise ValueError("retrieval needs at least one training model")
        self.embeddings = torch.cat(embeddings)  # (total views, D)
        self.owners = torch.cat(owners)  # (total views,) training model of each view

    def nearest(self, views: np.ndarray | torch.Tensor) -> int:
        """(S, H, W, 3) uint8 query views -> the index of the nearest training model."""
        query = view_embeddings(views, self.size)[None]  # (1, S, D)
        return int(model_similarity(query, self.embeddings, self.owners, len(self.programs))[0].argmax())


def score_retrieval(retrieval: ViewRetrieval, batches: Iterable[Mapping[str, Any]], workers: int, seed: int,
                    protocols: Sequence[str] = ("deepcad",)) -> tuple[dict[str, float], dict[str, str]]:
    """Metrics of retrieval's predictions over evaluation ``batches`` (the loaders' uint8 batches,
    so the views are the ones the model is shown), by the same protocol as the model's; returns
    the flat metrics and, per test id, the id of the training model retrieved."""
    from cadrecon.metrics.suite import score_predictions

    retrieved: dict[str, str] = {}

    def predictions():
        for batch in batches:
            programs: list[np.ndarray] = []
            for row, sample_id in enumerate(batch["id"]):
                views = batch["images"][row][batch["view_mask"][row]]  # (S, H, W, 3) uint8
                index = retrieval.nearest(views)
                programs.append(retrieval.programs[index])
                retrieved[sample_id] = retrieval.ids[index]
            yield programs, batch["cad"], batch["points"], list(batch["id"])

    return score_predictions(predictions(), workers=workers, seed=seed, protocols=protocols), retrieved
