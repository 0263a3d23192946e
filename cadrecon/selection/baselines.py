"""Pose-free policies: seeded random frames (the training-time augmentation) and uniform spread."""

from __future__ import annotations

import numpy as np

from cadrecon.selection.base import SELECTION, ViewCandidates, ViewSelectionPolicy, check_budget


@SELECTION.register("random")
class RandomSelection(ViewSelectionPolicy):
    """``k`` distinct frames drawn uniformly, seeded on ``seed`` and the sample's key.

    The draw is a pure function of (seed, key, V, k): the same sample gets the same views in
    every worker, rank and run, and different samples get different ones.
    """

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def select(self, frames: ViewCandidates, k: int) -> list[int]:
        k = check_budget(frames, k)
        picks = frames.rng(self.seed).choice(frames.num_views, size=k, replace=False)
        return sorted(int(i) for i in picks)


@SELECTION.register("uniform")
class UniformSelection(ViewSelectionPolicy):
    """Frames evenly spread over the sequence: the centre frame of each of ``k`` equal segments.

    Centring (rather than taking the first and the last frame) keeps the spacing even across
    the wrap of a closed orbit too: 36 frames, k = 8 gives 2, 6, 11, 15, 20, 24, 29, 33.
    """

    def select(self, frames: ViewCandidates, k: int) -> list[int]:
        k = check_budget(frames, k)
        return [int(i) for i in np.floor((np.arange(k) + 0.5) * frames.num_views / k)]
