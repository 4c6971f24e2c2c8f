"""The one place where conventions change. Each function has a round-trip test in tests/io.

Internal conventions of prago:

* pixels: COLMAP's, the upper-left image corner is (0, 0) and the centre of the upper-left pixel is
  (0.5, 0.5). Boxes in ``prago-boxes/1`` use the same corner origin. OpenCV keypoints put pixel centres
  at integer coordinates, so they are shifted by +0.5 on the way in (as hloc does).
* poses: ``cam_from_world`` (world-to-camera, COLMAP ``images.txt``), x right, y down, z forward
  (OpenCV axes). Relative poses are ``cam2_from_cam1``.
* quaternions: ``[w, x, y, z]``; pycolmap's ``Rotation3d`` wants ``[x, y, z, w]``.
* boxes from OpenCV (``cv::Rect``, selective search): cell ranges, corner origin, no shift.
* exports (``prago export``): nerfstudio / instant-ngp ``transform_matrix`` is camera-to-world with OpenGL
  camera axes, principal point unchanged; TUM trajectories are ``world_from_cam`` with ``[x, y, z, w]``
  quaternions.
"""

from __future__ import annotations

import numpy as np

from prago_cli.geometry.rigid import Rigid3

# OpenCV puts the centre of the top-left pixel at (0, 0); COLMAP (and prago) at (0.5, 0.5).
OPENCV_TO_COLMAP_PIXEL_SHIFT = 0.5


def opencv_to_colmap_pixels(xy: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates (pixel centres at integers) -> COLMAP/prago (centres at +0.5)."""
    return np.asarray(xy, dtype=np.float64) + OPENCV_TO_COLMAP_PIXEL_SHIFT


def colmap_to_opencv_pixels(xy: np.ndarray) -> np.ndarray:
    """COLMAP/prago pixel coordinates -> OpenCV's (inverse of :func:`opencv_to_colmap_pixels`)."""
    return np.asarray(xy, dtype=np.float64) - OPENCV_TO_COLMAP_PIXEL_SHIFT


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """prago/COLMAP-file order ``[w, x, y, z]`` -> pycolmap/scipy order ``[x, y, z, w]``."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """pycolmap/scipy order ``[x, y, z, w]`` -> prago/COLMAP-file order ``[w, x, y, z]``."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def cam_from_world_to_world_from_cam(cam_from_world: Rigid3) -> Rigid3:
    """w2c -> c2w (camera-to-world, the 7-Scenes / PoserNet ``camera_to_world`` convention)."""
    return cam_from_world.inverse()


def world_from_cam_to_cam_from_world(world_from_cam: Rigid3) -> Rigid3:
    """c2w -> w2c (inverse of :func:`cam_from_world_to_world_from_cam`)."""
    return world_from_cam.inverse()


# OpenGL / nerfstudio / Blender cameras look down -z with y up: flip the y and z camera axes.
OPENCV_TO_OPENGL_CAMERA_AXES = np.diag([1.0, -1.0, -1.0])


def opencv_c2w_to_opengl_c2w(world_from_cam: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world with OpenCV camera axes -> the same camera with OpenGL axes."""
    M = np.array(world_from_cam, dtype=np.float64, copy=True)
    M[:3, :3] = M[:3, :3] @ OPENCV_TO_OPENGL_CAMERA_AXES
    return M


def opengl_c2w_to_opencv_c2w(world_from_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_c2w_to_opengl_c2w` (the flip is its own inverse)."""
    return opencv_c2w_to_opengl_c2w(world_from_cam)


def rigid_to_pycolmap(pose: Rigid3):
    """prago :class:`Rigid3` -> ``pycolmap.Rigid3d`` (through the rotation matrix: no quaternion order)."""
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(pose.R, dtype=np.float64)), np.asarray(pose.t, dtype=np.float64))


def rigid_from_pycolmap(rigid) -> Rigid3:
    """``pycolmap.Rigid3d`` -> prago :class:`Rigid3`."""
    return Rigid3(np.array(rigid.rotation.matrix(), dtype=np.float64), np.array(rigid.translation, dtype=np.float64))


# ------------------------------------------------------------------------------------------------ boxes

# OpenCV's ``cv::Rect`` (x, y, w, h) covers the pixel cells x..x+w-1, y..y+h-1; in corner-origin pixels
# (prago's, COLMAP's) that cell range spans [x, x + w] x [y, y + h], so rectangles take no half-pixel shift.
# A copy resized from W x H to w x h maps corner coordinates linearly: x_full = x_small * (W / w).


def opencv_rects_to_xyxy(rects: np.ndarray, scale_xy: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """OpenCV rectangles ``(x, y, w, h)`` (N, 4) on a resized copy -> prago ``[x_min, y_min, x_max, y_max]``.

    ``scale_xy`` = (full width / copy width, full height / copy height).
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    sx, sy = float(scale_xy[0]), float(scale_xy[1])
    return np.stack([r[:, 0] * sx, r[:, 1] * sy, (r[:, 0] + r[:, 2]) * sx, (r[:, 1] + r[:, 3]) * sy], axis=1)


def xyxy_to_opencv_rects(xyxy: np.ndarray, scale_xy: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Inverse of :func:`opencv_rects_to_xyxy` (float ``(x, y, w, h)`` on the copy)."""
    b = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    sx, sy = float(scale_xy[0]), float(scale_xy[1])
    return np.stack([b[:, 0] / sx, b[:, 1] / sy, (b[:, 2] - b[:, 0]) / sx, (b[:, 3] - b[:, 1]) / sy], axis=1)


# ------------------------------------------------------------------------------------------------ export

# nerfstudio and instant-ngp cast a pixel's ray through (u + 0.5, v + 0.5): their pixel origin is the
# upper-left image corner, as COLMAP's, so a COLMAP principal point is written to transforms.json unchanged
# (nerfstudio's own colmap_to_json copies it too). The shift is zero, named here so the decision is explicit.
COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT = 0.0


def cam_from_world_to_opengl_c2w(cam_from_world: Rigid3) -> np.ndarray:
    """prago ``cam_from_world`` (OpenCV axes) -> 4x4 camera-to-world with OpenGL camera axes
    (x right, y up, the camera looks down -z): nerfstudio's / instant-ngp's ``transform_matrix``."""
    return opencv_c2w_to_opengl_c2w(cam_from_world_to_world_from_cam(cam_from_world).matrix())


def opengl_c2w_to_cam_from_world(c2w_gl: np.ndarray) -> Rigid3:
    """Inverse of :func:`cam_from_world_to_opengl_c2w`."""
    return world_from_cam_to_cam_from_world(Rigid3.from_matrix(opengl_c2w_to_opencv_c2w(np.asarray(c2w_gl))))


def cam_from_world_to_tum(cam_from_world: Rigid3) -> np.ndarray:
    """prago ``cam_from_world`` -> a TUM RGB-D trajectory pose ``[tx, ty, tz, qx, qy, qz, qw]``.

    TUM gives the camera in the world (``world_from_cam``: t is the optical centre) with the optical
    frame's axes (x right, y down, z forward: OpenCV's), as a Hamilton unit quaternion in x, y, z, w
    order; the sign is fixed to ``qw >= 0``.
    """
    from prago_cli.geometry.rotations import matrix_to_quat

    world_from_cam = cam_from_world_to_world_from_cam(cam_from_world)
    q_xyzw = quat_wxyz_to_xyzw(matrix_to_quat(world_from_cam.R))
    return np.concatenate([np.asarray(world_from_cam.t, dtype=np.float64), q_xyzw])


def tum_to_cam_from_world(pose: np.ndarray) -> Rigid3:
    """Inverse of :func:`cam_from_world_to_tum` (the quaternion is normalised)."""
    from prago_cli.geometry.rotations import quat_to_matrix

    pose = np.asarray(pose, dtype=np.float64).reshape(7)
    world_from_cam = Rigid3(quat_to_matrix(quat_xyzw_to_wxyz(pose[3:7])), pose[:3].copy())
    return world_from_cam_to_cam_from_world(world_from_cam)
