"""Midpoint triangulation of two viewing rays: the one copy that two-view geometry and the networks' inputs use."""

from __future__ import annotations

import numpy as np

from prago_cli.geometry.rigid import Rigid3


def midpoint_depths(cam2_from_cam1: Rigid3, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of the rays of correspondences ``x1 <-> x2`` (normalised coordinates, (N, 2) each).

    Solves ``s1 r1 - s2 r2 = c2`` in the least-squares sense for each correspondence, in camera-1 axes:
    ``r1 = [x1, 1]``, ``r2 = R^T [x2, 1]`` (camera-2 rays), ``c2`` the centre of camera 2.

    Returns:
        ``(s1, s2, r1, r2, c2)``: (N,) depths along ``r1`` and ``r2`` (positive in front of each camera), the
        (N, 3) rays and the (3,) centre; the midpoint is ``0.5 * (s1 r1 + c2 + s2 r2)``.
    """
    r1 = np.c_[x1, np.ones(len(x1))]
    r2 = np.c_[x2, np.ones(len(x2))] @ cam2_from_cam1.R  # rays of camera 2 in camera-1 axes
    c2 = cam2_from_cam1.inverse().t  # centre of camera 2 in camera-1 coordinates
    a11 = (r1 * r1).sum(1)
    a12 = -(r1 * r2).sum(1)
    a22 = (r2 * r2).sum(1)
    b1 = r1 @ c2
    b2 = -(r2 @ c2)
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    s1 = (b1 * a22 - a12 * b2) / det
    s2 = (a11 * b2 - a12 * b1) / det
    return s1, s2, r1, r2, c2


def midpoints(cam2_from_cam1: Rigid3, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N, 3) midpoint triangulations in camera-1 coordinates (see :func:`midpoint_depths`)."""
    s1, s2, r1, r2, c2 = midpoint_depths(cam2_from_cam1, x1, x2)
    return 0.5 * (s1[:, None] * r1 + (c2 + s2[:, None] * r2))
