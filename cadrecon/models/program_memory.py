"""The program memory (beyond the paper): the training programs, indexed by how their views look,
and the nearest one retrieved for every input, for the decoder to copy and edit.

Why: a lookup of the nearest training program by 28 x 28 thumbnails outscores a decoder that
writes every argument from scratch on shape (IoU), and the decoder is better at what a lookup
cannot know (where the part is and how large, which only the cameras say). Handing the decoder
the retrieved program lets it keep what the lookup got right and rewrite the rest; with the copy
bias of :class:`cadrecon.models.decoder.RetrievedProgramCopy` it starts out as the lookup.

The index, as :mod:`cadrecon.eval.retrieval`'s baseline has it (the same thumbnail and the same
match, :func:`view_thumbnails` and :func:`model_similarity`):

* each training model's views as 28 x 28 grayscale thumbnails, background 0, stored as uint8
  (``index_views`` of each orbit, evenly spaced, to bound the memory: 800 models x 12 views is
  7.5 MB);
* an input's distance to a training model: for each input view the most similar stored view
  (cosine), averaged over the input's real views.

In training every sample is matched against the other training models only (its own id is
excluded), so what the decoder learns to trust is what a test input will get: the nearest
*other* program.

The memory is data of the run, not weights: :meth:`ProgramMemory.build` fills it from the
training split when a fit starts (``CadReconModule.on_fit_start``), a checkpoint carries it (so
``cadrecon test`` and ``reconstruct`` retrieve from the run's own training programs), and a
state dict without it (a shipped starting point) leaves it empty, to be built.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cadrecon.cad.constants import EOS_IDX, MAX_TOTAL_LEN
from cadrecon.cad.deepcad_io import pad_vector

THUMBNAIL = 28
_BUFFERS = ("thumbnails", "owners", "programs", "keys")


def view_thumbnails(images: np.ndarray | Tensor, size: int = THUMBNAIL) -> Tensor:
    """Views -> (V, size * size) grayscale thumbnails in 0..255 with the white background at 0
    (area-averaged, not normalised). ``images``: uint8 (V, H, W, 3) as decoded, or the model's
    float (V, 3, H, W) in [0, 1]."""
    x = images if isinstance(images, Tensor) else torch.from_numpy(np.asarray(images))
    if x.dtype == torch.uint8:
        gray = x.float().mean(-1)  # (V, H, W)
    else:
        gray = x.float().mean(-3) * 255.0  # (V, H, W)
    return F.adaptive_avg_pool2d((255.0 - gray)[:, None], size)[:, 0].flatten(1)  # (V, size * size)


def model_similarity(query: Tensor, index: Tensor, owners: Tensor, n_models: int,
                     query_mask: Tensor | None = None) -> Tensor:
    """Unit-norm query thumbnails (B, S, D) against unit-norm index thumbnails (N_views, D) owned by
    ``owners`` (N_views,) -> (B, n_models): per query view its best view of each model (cosine),
    averaged over the query's real views (``query_mask`` (B, S); all real if None)."""
    similarity = query @ index.T  # (B, S, N_views)
    best = similarity.new_full((*similarity.shape[:2], n_models), -2.0)
    best.scatter_reduce_(2, owners.expand_as(similarity), similarity, reduce="amax")  # (B, S, N)
    if query_mask is None:
        return best.mean(1)
    weights = query_mask.to(best.dtype)
    return (best * weights[..., None]).sum(1) / weights.sum(1, keepdim=True).clamp_min(1.0)


def sample_key(sample_id: str) -> int:
    """A sample id -> a stable signed 64-bit key (the memory's record of whose program it is)."""
    return int.from_bytes(hashlib.blake2b(sample_id.encode(), digest_size=8).digest(), "little", signed=True)


class ProgramMemory(nn.Module):
    """Training programs and their thumbnails (module doc); :meth:`forward` retrieves.

    Args:
        index_views: views kept per training model, evenly spaced over its orbit (None: all).
        thumbnail: thumbnail side in pixels.
    """

    sized_by_data = True  # its buffers are as long as the training split (checkpoint_io.data_sized_prefixes)

    def __init__(self, index_views: int | None = 12, thumbnail: int = THUMBNAIL) -> None:
        super().__init__()
        if index_views is not None and index_views < 1:
            raise ValueError(f"program memory index_views must be >= 1 or null (all), got {index_views}")
        self.index_views = index_views
        self.thumbnail = thumbnail
        area = thumbnail * thumbnail
        self.register_buffer("thumbnails", torch.zeros(0, area, dtype=torch.uint8))  # (N_views, t*t)
        self.register_buffer("owners", torch.zeros(0, dtype=torch.int64))  # (N_views,) model of each view
        self.register_buffer("programs", torch.zeros(0, MAX_TOTAL_LEN, 17, dtype=torch.int16))  # (N, 60, 17)
        self.register_buffer("keys", torch.zeros(0, dtype=torch.int64))  # (N,) sample_key of each id
        self._unit = None  # cached unit-norm float thumbnails

    def __len__(self) -> int:
        return int(self.programs.shape[0])

    def _kept_views(self, n: int) -> np.ndarray:
        if self.index_views is None or n <= self.index_views:
            return np.arange(n)
        return np.unique(np.linspace(0, n, self.index_views, endpoint=False).astype(int))

    def build(self, samples: Iterable[Any]) -> None:
        """Fill the memory from ``samples`` (``ModelSample``: ``id``, uint8 ``images``, ``cad``),
        replacing what it held."""
        thumbs, owners, programs, keys = [], [], [], []
        for index, sample in enumerate(samples):
            views = sample.images[self._kept_views(len(sample.images))]
            thumbs.append(view_thumbnails(views, self.thumbnail).round().clamp(0, 255).to(torch.uint8))
            owners.append(torch.full((len(views),), index, dtype=torch.int64))
            programs.append(torch.from_numpy(pad_vector(np.asarray(sample.cad)).astype(np.int16)))
            keys.append(sample_key(sample.id))
        if not programs:
            raise ValueError("the program memory needs at least one training model, got none")
        device = self.programs.device
        self.thumbnails = torch.cat(thumbs).to(device)
        self.owners = torch.cat(owners).to(device)
        self.programs = torch.stack(programs).to(device)
        self.keys = torch.tensor(keys, dtype=torch.int64, device=device)
        self._unit = None

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs) -> None:
        # the memory's size is the run's: take the stored buffers as they are; absent, stay empty
        present = [name for name in _BUFFERS if prefix + name in state_dict]
        if present and len(present) != len(_BUFFERS):
            error_msgs.append(f"{prefix[:-1]}: a program memory needs all of {list(_BUFFERS)}, got {present}")
            return
        for name in present:
            setattr(self, name, state_dict[prefix + name].to(getattr(self, name).device))
        self._unit = None

    def _unit_thumbnails(self) -> Tensor:
        if self._unit is None or self._unit.device != self.thumbnails.device:
            self._unit = F.normalize(self.thumbnails.float(), dim=1)
        return self._unit

    def similarity(self, images: Tensor, view_mask: Tensor) -> Tensor:
        """images (B, S, 3, H, W) float in [0, 1], view_mask (B, S) -> (B, N) each row's similarity
        to every stored model (:func:`model_similarity`)."""
        if len(self) == 0:
            raise RuntimeError("the program memory is empty: it is built from the training split when a fit "
                               "starts, or comes with a checkpoint of a run that had one")
        B, S = images.shape[:2]
        query = F.normalize(view_thumbnails(images.flatten(0, 1), self.thumbnail), dim=1).view(B, S, -1)
        return model_similarity(query, self._unit_thumbnails(), self.owners, len(self), view_mask)

    def nearest(self, images: Tensor, view_mask: Tensor, exclude: Sequence[str] | None = None, k: int = 1) -> Tensor:
        """images (B, S, 3, H, W) float in [0, 1], view_mask (B, S) -> (B, k) indices of the ``k``
        nearest stored models, nearest first; ``exclude``: per row, an id whose own program may
        not be retrieved."""
        if len(self) == 0:
            raise RuntimeError("the program memory is empty: it is built from the training split when a fit "
                               "starts, or comes with a checkpoint of a run that had one")
        if exclude is not None and len(self) == 1:
            raise RuntimeError("the program memory holds one model: nothing is left once a sample's own "
                               "program is excluded")
        scores = self.similarity(images, view_mask)  # (B, N)
        if exclude is not None:
            own = torch.tensor([sample_key(i) for i in exclude], device=scores.device)
            scores = scores.masked_fill(self.keys[None, :] == own[:, None], float("-inf"))
        return scores.topk(min(k, len(self) - (exclude is not None)), dim=1).indices

    def nearest_with_commands(self, images: Tensor, view_mask: Tensor, commands: Sequence[np.ndarray],
                              k: int = 1) -> list[list[int]]:
        """Per row, the ``k`` nearest stored models (as :meth:`nearest`) among those whose command
        sequence is ``commands[row]`` (the command column of a program, EOS rows optional), nearest
        first; fewer (or none) where fewer stored programs have that sequence."""
        scores = self.similarity(images, view_mask)  # (B, N)
        stored = self.programs[:, :, 0].long()  # (N, 60), EOS-padded
        rows = []
        for row, sequence in enumerate(commands):
            sequence = np.asarray(sequence)[:MAX_TOTAL_LEN]
            wanted = torch.full((MAX_TOTAL_LEN,), EOS_IDX, dtype=stored.dtype, device=stored.device)
            wanted[:len(sequence)] = torch.from_numpy(sequence.astype(np.int64))
            same = (stored == wanted).all(1)
            if not same.any():
                rows.append([])
                continue
            masked = scores[row].masked_fill(~same, float("-inf"))
            rows.append(masked.topk(min(k, int(same.sum()))).indices.tolist())
        return rows

    @torch.no_grad()
    def forward(self, images: Tensor, view_mask: Tensor, exclude: Sequence[str] | None = None) -> Tensor:
        """-> (B, 60, 17) int64 padded program of each row's nearest stored model (:meth:`nearest`)."""
        return self.programs[self.nearest(images, view_mask, exclude)[:, 0]].long()
