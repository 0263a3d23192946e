"""Sketch-plane orientation as DeepCAD encodes it: angles theta, phi, gamma (``cadlib/math_utils.py``).

theta and phi are the spherical angles of the plane normal, gamma the rotation of the plane's x
axis about it from a reference axis. DeepCAD computes phi with ``arctan`` rather than ``arctan2``,
so phi lies in (-pi/2, pi/2) and a normal with x < 0 decodes to the *opposite* normal (the frame
comes out turned 180 degrees about an in-plane axis). Both of DeepCAD's paths, JSON and vector,
have this quirk and it is kept here: it is what DeepCAD's data and point clouds were made with.

The plane origin is not part of the orientation: on both paths DeepCAD builds the sketch at the
extrude's ``sketch_pos``, so :class:`cadrecon.cad.extrude.Extrude` holds it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cadrecon.cad import quantization as Q


def cartesian_to_polar(vector: np.ndarray) -> np.ndarray:
    """(theta, phi) of a 3-D direction, rounded to 6 decimals first as DeepCAD does."""
    vector = np.asarray(vector, dtype=float).round(6)
    norm = np.linalg.norm(vector)
    theta = np.arccos(vector[2] / norm)
    phi = np.arctan(vector[1] / (vector[0] + 1e-15))
    return np.array([theta, phi])


def polar_to_cartesian(theta: float, phi: float) -> np.ndarray:
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])


def _rotate_about_y(vector: np.ndarray, angle: float) -> np.ndarray:
    matrix = np.array([[np.cos(angle), 0, np.sin(angle)],
                       [0, 1, 0],
                       [-np.sin(angle), 0, np.cos(angle)]])
    return np.dot(matrix, vector)


def _rotate_about_z(vector: np.ndarray, angle: float) -> np.ndarray:
    matrix = np.array([[np.cos(angle), -np.sin(angle), 0],
                       [np.sin(angle), np.cos(angle), 0],
                       [0, 0, 1]])
    return np.dot(matrix, vector)


def _reference_x(theta: float, phi: float) -> np.ndarray:
    return _rotate_about_z(_rotate_about_y(np.array([1, 0, 0]), theta), phi)


def frame_to_angles(normal: np.ndarray, x_axis: np.ndarray) -> tuple[float, float, float]:
    """DeepCAD's ``polar_parameterization``."""
    theta, phi = cartesian_to_polar(normal)
    reference = _reference_x(theta, phi)
    gamma = np.arccos(np.dot(x_axis, reference).round(6))
    if np.dot(np.cross(reference, x_axis), normal) < 0:
        gamma = -gamma
    return theta, phi, gamma


def angles_to_frame(theta: float, phi: float, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """DeepCAD's ``polar_parameterization_inverse``: (normal, x_axis)."""
    normal = polar_to_cartesian(theta, phi)
    reference = _reference_x(theta, phi)
    reference_y = np.cross(normal, reference)
    return normal, reference * np.cos(gamma) + reference_y * np.sin(gamma)


@dataclass(frozen=True)
class CoordSystem:
    """Orientation of a sketch plane: radians, or 8-bit codes when ``quantized``.

    ``y_polar`` is the JSON's own y axis in polar form, which DeepCAD's JSON path uses instead of
    ``normal x x_axis``; it is not part of the vector, so quantizing drops it.
    """

    theta: float
    phi: float
    gamma: float
    y_polar: tuple[float, float] | None = None
    is_quantized: bool = False

    @staticmethod
    def from_axes(normal: np.ndarray, x_axis: np.ndarray, y_axis: np.ndarray | None = None) -> CoordSystem:
        theta, phi, gamma = frame_to_angles(normal, x_axis)
        y_polar = None if y_axis is None else tuple(cartesian_to_polar(y_axis))
        return CoordSystem(theta, phi, gamma, y_polar)

    @staticmethod
    def from_codes(theta: int, phi: int, gamma: int) -> CoordSystem:
        return CoordSystem(int(theta), int(phi), int(gamma), None, True)

    @property
    def codes(self) -> tuple[int, int, int]:
        if not self.is_quantized:
            raise ValueError("CoordSystem.codes needs a quantized plane (call quantized() first)")
        return self.theta, self.phi, self.gamma

    def quantized(self) -> CoordSystem:
        theta, phi, gamma = Q.angle_to_code(np.array([self.theta, self.phi, self.gamma]))
        return CoordSystem.from_codes(theta, phi, gamma)

    def dequantized(self) -> CoordSystem:
        if not self.is_quantized:
            return self
        theta, phi, gamma = Q.code_to_angle(np.array([self.theta, self.phi, self.gamma]))
        return CoordSystem(theta, phi, gamma)

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normal, x_axis, y_axis) as DeepCAD's ``create_CAD`` uses them."""
        plane = self.dequantized()
        normal, x_axis = angles_to_frame(plane.theta, plane.phi, plane.gamma)
        if plane.y_polar is None:
            return normal, x_axis, np.cross(normal, x_axis)
        return normal, x_axis, polar_to_cartesian(*plane.y_polar)
