"""What every view-selection policy takes and returns, and the ``selection`` registry."""

from __future__ import annotations

import zlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cadrecon.registry import Registry


@dataclass(frozen=True)
class ViewCandidates:
    """The frames a policy chooses from, in trajectory (video) order.

    images: (V, H, W, 3) uint8, or float in [0, 1].
    intrinsics: (V, 3, 3) pixels, or None. extrinsics: (V, 3, 4) camera-from-world (OpenCV),
    or None for a video without cameras. masks: (V, H, W) foreground, or None.
    key: a stable name of the sample (its id): policies that draw at random seed on it, so a
    sample gets the same views whichever worker or rank reads it.
    """

    images: np.ndarray
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None
    masks: np.ndarray | None = None
    key: str = ""

    def __post_init__(self) -> None:
        images = np.asarray(self.images)
        if images.ndim != 4 or images.shape[-1] != 3 or len(images) == 0:
            raise ValueError(f"images must have shape (V, H, W, 3) with V >= 1, got {images.shape}")
        object.__setattr__(self, "images", images)
        expected = {"intrinsics": (3, 3), "extrinsics": (3, 4), "masks": images.shape[1:3]}
        for name, tail in expected.items():
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value)
            if value.shape != (len(images), *tail):
                raise ValueError(f"{name} must have shape {(len(images), *tail)}, got {value.shape}")
            object.__setattr__(self, name, value)

    @property
    def num_views(self) -> int:
        return len(self.images)

    @property
    def has_cameras(self) -> bool:
        return self.extrinsics is not None

    def rng(self, seed: int) -> np.random.Generator:
        """A generator that depends only on ``seed`` and this sample's key."""
        return np.random.default_rng([seed, zlib.crc32(self.key.encode())])


class ViewSelectionPolicy(ABC):
    """Chooses ``k`` of the candidate frames. Entries of ``SELECTION`` implement this."""

    @abstractmethod
    def select(self, frames: ViewCandidates, k: int) -> list[int]:
        """Indices of the chosen frames, sorted (trajectory order, as the model trains on).

        ``k >= V`` returns every frame.
        """


SELECTION: Registry[ViewSelectionPolicy] = Registry("selection")


def check_budget(frames: ViewCandidates, k: int) -> int:
    """The number of frames to pick: ``k``, capped at the number of candidates."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"view budget k must be a positive integer, got {k!r}")
    return min(int(k), frames.num_views)


def build_policy(spec: str | Mapping[str, Any]) -> ViewSelectionPolicy:
    """A policy from its registry name, or from a config mapping ``{"name": ..., **arguments}``."""
    if isinstance(spec, str):
        return SELECTION.build(spec)
    arguments = dict(spec)
    if "name" not in arguments:
        raise ValueError(f"selection config needs a 'name' (one of {SELECTION.names()}), got {sorted(arguments)}")
    return SELECTION.build(arguments.pop("name"), **arguments)


def select_views(policy: str, images: np.ndarray, intrinsics: np.ndarray | None,
                 extrinsics: np.ndarray | None, k: int, *, masks: np.ndarray | None = None,
                 sample_id: str = "", **policy_kwargs: Any) -> list[int]:
    """One-call form: build ``policy`` with ``policy_kwargs`` and choose ``k`` of the frames."""
    frames = ViewCandidates(images, intrinsics, extrinsics, masks, key=sample_id)
    return SELECTION.build(policy, **policy_kwargs).select(frames, k)
