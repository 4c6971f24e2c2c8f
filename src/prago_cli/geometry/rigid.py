"""A rigid transform with frame-explicit use: ``b_from_a = Rigid3(R, t)`` maps ``x_b = R @ x_a + t``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Rigid3:
    """Rigid transform ``x_b = R @ x_a + t``; name variables ``b_from_a`` (e.g. ``cam_from_world``)."""

    R: np.ndarray  # (3, 3) rotation
    t: np.ndarray  # (3,) translation

    @staticmethod
    def identity() -> "Rigid3":
        return Rigid3(np.eye(3), np.zeros(3))

    def inverse(self) -> "Rigid3":
        """``a_from_b`` for ``self = b_from_a``."""
        Rt = self.R.T
        return Rigid3(Rt, -Rt @ self.t)

    def __mul__(self, other: "Rigid3") -> "Rigid3":
        """Composition: ``c_from_b * b_from_a = c_from_a``."""
        return Rigid3(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Transform points (..., 3)."""
        return np.asarray(x) @ self.R.T + self.t

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    @staticmethod
    def from_matrix(M: np.ndarray) -> "Rigid3":
        M = np.asarray(M, dtype=float)
        return Rigid3(M[:3, :3].copy(), M[:3, 3].copy())

    def centre(self) -> np.ndarray:
        """For ``cam_from_world``: the camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t


def relative_pose(cam1_from_world: Rigid3, cam2_from_world: Rigid3) -> Rigid3:
    """``cam2_from_cam1`` from two absolute ``cam_from_world`` poses."""
    return cam2_from_world * cam1_from_world.inverse()
