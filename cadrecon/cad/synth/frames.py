"""Sketch plane orientations as DeepCAD encodes them: a JSON-style frame and the axes its 8-bit codes
decode to."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cadrecon.cad.plane import CoordSystem


@dataclass(frozen=True)
class Frame:
    """A sketch plane's orientation: the JSON-style axes it is encoded from and the axes the
    kernel builds with (decoded from its 8-bit codes). ``exact``: the decoded axes are world
    axes, so plane levels along the normal survive quantization unchanged."""

    normal_in: tuple[float, float, float]
    x_in: tuple[float, float, float]
    normal: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray
    exact: bool

    @staticmethod
    def encode(normal_in: Sequence[float], x_in: Sequence[float]) -> Frame:
        plane = CoordSystem.from_axes(np.asarray(normal_in, dtype=float), np.asarray(x_in, dtype=float))
        normal, x_axis, y_axis = plane.quantized().axes()
        axes = np.stack([normal, x_axis, y_axis])
        exact = bool(np.all(np.abs(np.abs(axes) - np.round(np.abs(axes))) < 1e-12))
        if exact:  # drop the 1e-17 noise of cos(pi / 2)
            normal, x_axis, y_axis = (np.round(a) + 0.0 for a in (normal, x_axis, y_axis))
        return Frame(tuple(float(c) for c in normal_in), tuple(float(c) for c in x_in), normal, x_axis, y_axis, exact)

    @property
    def plane(self) -> CoordSystem:
        return CoordSystem.from_axes(np.array(self.normal_in), np.array(self.x_in))

    def local_axes(self) -> np.ndarray:
        """(3, 3): rows x, y, normal."""
        return np.stack([self.x_axis, self.y_axis, self.normal])


def _random_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    x_axis = np.cross(normal, helper)
    x_axis /= np.linalg.norm(x_axis)
    angle = rng.uniform(0, 2 * math.pi)
    x_axis = x_axis * math.cos(angle) + np.cross(normal, x_axis) * math.sin(angle)
    return normal, x_axis
