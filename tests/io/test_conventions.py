"""Round trips for every conversion in prago_cli.io.conventions, checked against pycolmap, scipy and OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation as SciRot

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import matrix_to_quat, quat_to_matrix, random_rotation
from prago_cli.io.conventions import (
    OPENCV_TO_COLMAP_PIXEL_SHIFT,
    OPENCV_TO_OPENGL_CAMERA_AXES,
    cam_from_world_to_world_from_cam,
    colmap_to_opencv_pixels,
    opencv_c2w_to_opengl_c2w,
    opencv_to_colmap_pixels,
    opengl_c2w_to_opencv_c2w,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rigid_from_pycolmap,
    rigid_to_pycolmap,
    world_from_cam_to_cam_from_world,
)
from synthetic import look_at, pinhole_camera


def _random_pose(rng) -> Rigid3:
    return Rigid3(random_rotation(rng), rng.normal(size=3))


# ----------------------------------------------------------------------------------- pixels


def test_pixel_shift_round_trip(rng):
    xy = rng.uniform(-10, 700, size=(50, 2))
    np.testing.assert_allclose(opencv_to_colmap_pixels(xy), xy + 0.5)
    np.testing.assert_allclose(colmap_to_opencv_pixels(opencv_to_colmap_pixels(xy)), xy, atol=1e-12)
    np.testing.assert_allclose(opencv_to_colmap_pixels(colmap_to_opencv_pixels(xy)), xy, atol=1e-12)
    assert OPENCV_TO_COLMAP_PIXEL_SHIFT == 0.5
    # the centre of the top-left pixel
    np.testing.assert_allclose(opencv_to_colmap_pixels(np.array([0, 0])), [0.5, 0.5])
    assert opencv_to_colmap_pixels(np.array([[1, 2]], dtype=np.int32)).dtype == np.float64


def test_pixel_shift_agrees_with_pycolmap_and_opencv_projection(rng):
    """pycolmap (COLMAP pixels, cx = W/2) and cv2.projectPoints (cx = W/2 - 0.5) differ by exactly the shift."""
    cam = pinhole_camera()
    fx, fy, cx, cy = cam.params
    X = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(2, 5, 20)]
    colmap_uv = np.asarray(cam.to_pycolmap().img_from_cam(X))
    K_cv = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
    cv_uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K_cv, None)
    np.testing.assert_allclose(opencv_to_colmap_pixels(cv_uv.reshape(-1, 2)), colmap_uv, atol=1e-9)
    np.testing.assert_allclose(colmap_to_opencv_pixels(colmap_uv), cv_uv.reshape(-1, 2), atol=1e-9)
    # the optical axis hits the image centre in COLMAP pixels
    np.testing.assert_allclose(cam.to_pycolmap().img_from_cam(np.array([[0, 0, 1.0]]))[0], [cam.width / 2, cam.height / 2])


# ----------------------------------------------------------------------------------- quaternions


def test_quaternion_orders_round_trip(rng):
    q = rng.normal(size=(10, 4))
    np.testing.assert_allclose(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)), q)
    np.testing.assert_allclose(quat_wxyz_to_xyzw(quat_xyzw_to_wxyz(q)), q)
    np.testing.assert_allclose(quat_wxyz_to_xyzw(np.array([1.0, 2, 3, 4])), [2, 3, 4, 1])
    np.testing.assert_allclose(quat_xyzw_to_wxyz(np.array([2.0, 3, 4, 1])), [1, 2, 3, 4])
    assert quat_wxyz_to_xyzw(rng.normal(size=(2, 3, 4))).shape == (2, 3, 4)


def test_quaternion_orders_against_pycolmap_and_scipy(rng):
    for R in random_rotation(rng, 10):
        q_wxyz = matrix_to_quat(R)
        q_xyzw = quat_wxyz_to_xyzw(q_wxyz)
        np.testing.assert_allclose(pycolmap.Rotation3d(q_xyzw).matrix(), R, atol=1e-12)
        np.testing.assert_allclose(SciRot.from_quat(q_xyzw).as_matrix(), R, atol=1e-12)
        back = quat_xyzw_to_wxyz(np.asarray(pycolmap.Rotation3d(R).quat))
        back = back if back[0] >= 0 else -back
        np.testing.assert_allclose(back, q_wxyz, atol=1e-12)
        np.testing.assert_allclose(quat_to_matrix(quat_xyzw_to_wxyz(SciRot.from_matrix(R).as_quat())), R, atol=1e-12)


# ----------------------------------------------------------------------------------- poses


def test_w2c_c2w_round_trip(rng):
    cam_from_world = _random_pose(rng)
    world_from_cam = cam_from_world_to_world_from_cam(cam_from_world)
    X = rng.normal(size=(6, 3))
    np.testing.assert_allclose(world_from_cam.apply(cam_from_world.apply(X)), X, atol=1e-12)
    np.testing.assert_allclose(world_from_cam.t, cam_from_world.centre(), atol=1e-12)  # c2w translation = centre
    back = world_from_cam_to_cam_from_world(world_from_cam)
    np.testing.assert_allclose(back.R, cam_from_world.R, atol=1e-12)
    np.testing.assert_allclose(back.t, cam_from_world.t, atol=1e-12)


def test_opencv_opengl_axes_on_a_known_camera():
    centre = np.array([3.0, -2.0, 1.5])
    target = np.array([0.0, 0.0, 0.5])
    cam_from_world = look_at(centre, target)
    forward = (target - centre) / np.linalg.norm(target - centre)
    # the OpenCV camera looks down its +z axis
    np.testing.assert_allclose(cam_from_world.apply(target)[:2], 0.0, atol=1e-12)
    assert cam_from_world.apply(target)[2] > 0
    c2w_cv = cam_from_world_to_world_from_cam(cam_from_world).matrix()
    c2w_gl = opencv_c2w_to_opengl_c2w(c2w_cv)
    np.testing.assert_allclose(c2w_gl[:3, 3], centre, atol=1e-12)  # same centre
    np.testing.assert_allclose(c2w_cv[:3, :3] @ [0, 0, 1.0], forward, atol=1e-12)
    # the OpenGL camera looks down -z: world_from_cam (0, 0, -1) is the OpenCV +z viewing direction
    np.testing.assert_allclose(c2w_gl[:3, :3] @ [0, 0, -1.0], forward, atol=1e-12)
    np.testing.assert_allclose((c2w_gl @ [0, 0, -1.0, 0])[:3], c2w_cv[:3, :3] @ [0, 0, 1.0], atol=1e-12)
    # y up in OpenGL (world z is up here), y down in OpenCV; x agrees
    assert (c2w_gl[:3, :3] @ [0, 1.0, 0])[2] > 0
    assert (c2w_cv[:3, :3] @ [0, 1.0, 0])[2] < 0
    np.testing.assert_allclose(c2w_gl[:3, 0], c2w_cv[:3, 0])
    assert np.linalg.det(c2w_gl[:3, :3]) == pytest.approx(1.0)


def test_opencv_opengl_round_trip_and_no_mutation(rng):
    M = cam_from_world_to_world_from_cam(_random_pose(rng)).matrix()
    M0 = M.copy()
    gl = opencv_c2w_to_opengl_c2w(M)
    np.testing.assert_array_equal(M, M0)
    np.testing.assert_allclose(opengl_c2w_to_opencv_c2w(gl), M, atol=1e-15)
    np.testing.assert_allclose(gl[:3, :3], M[:3, :3] @ np.diag([1, -1, -1.0]))
    np.testing.assert_allclose(gl[3], [0, 0, 0, 1])
    np.testing.assert_allclose(OPENCV_TO_OPENGL_CAMERA_AXES @ OPENCV_TO_OPENGL_CAMERA_AXES, np.eye(3))


def test_rigid_pycolmap_round_trip(rng):
    for _ in range(5):
        pose = _random_pose(rng)
        pc = rigid_to_pycolmap(pose)
        np.testing.assert_allclose(np.asarray(pc.rotation.matrix()), pose.R, atol=1e-12)
        np.testing.assert_allclose(np.asarray(pc.translation), pose.t, atol=1e-12)
        X = rng.normal(size=3)
        np.testing.assert_allclose(np.asarray(pc * X), pose.apply(X), atol=1e-12)
        back = rigid_from_pycolmap(pc)
        np.testing.assert_allclose(back.R, pose.R, atol=1e-12)
        np.testing.assert_allclose(back.t, pose.t, atol=1e-12)
        # composition and inverse agree with pycolmap's
        other = _random_pose(rng)
        comp = rigid_from_pycolmap(rigid_to_pycolmap(pose) * rigid_to_pycolmap(other))
        np.testing.assert_allclose(comp.matrix(), (pose * other).matrix(), atol=1e-12)
        np.testing.assert_allclose(rigid_from_pycolmap(pc.inverse()).matrix(), pose.inverse().matrix(), atol=1e-12)


# ----------------------------------------------------------------------------------- boxes and exports (issue #5)

from prago_cli.io.conventions import (  # noqa: E402
    COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT,
    cam_from_world_to_opengl_c2w,
    cam_from_world_to_tum,
    opencv_rects_to_xyxy,
    opengl_c2w_to_cam_from_world,
    tum_to_cam_from_world,
    xyxy_to_opencv_rects,
)


def test_opencv_rects_round_trip_and_cell_coverage(rng):
    rects = np.c_[rng.integers(0, 300, (20, 2)), rng.integers(1, 100, (20, 2))]
    scale = (640 / 320, 512 / 213)
    xyxy = opencv_rects_to_xyxy(rects, scale)
    np.testing.assert_allclose(xyxy_to_opencv_rects(xyxy, scale), rects, atol=1e-9)
    np.testing.assert_allclose(opencv_rects_to_xyxy(xyxy_to_opencv_rects(xyxy, scale), scale), xyxy, atol=1e-9)
    # a 1-pixel rect at cell (0, 0) covers the corner-origin square [0, 1] x [0, 1]: no half-pixel shift
    np.testing.assert_allclose(opencv_rects_to_xyxy(np.array([[0, 0, 1, 1]])), [[0, 0, 1, 1]])
    # the whole copy maps onto the whole full-size image
    np.testing.assert_allclose(opencv_rects_to_xyxy(np.array([[0, 0, 320, 213]]), scale), [[0, 0, 640, 512]])


def test_rect_of_a_mask_is_its_cell_range():
    """cv2.boundingRect of a filled block of pixel cells gives the block's corner-origin extent."""
    mask = np.zeros((40, 50), np.uint8)
    mask[5:17, 9:30] = 1  # rows 5..16, columns 9..29
    x, y, w, h = cv2.boundingRect(mask)
    np.testing.assert_allclose(opencv_rects_to_xyxy(np.array([[x, y, w, h]])), [[9, 5, 30, 17]])


def test_opengl_c2w_round_trip_and_known_camera(rng):
    for _ in range(5):
        pose = _random_pose(rng)
        back = opengl_c2w_to_cam_from_world(cam_from_world_to_opengl_c2w(pose))
        np.testing.assert_allclose(back.matrix(), pose.matrix(), atol=1e-12)
    centre, target = np.array([1.0, 2.0, 0.5]), np.array([0.0, 0.0, 0.0])
    c2w = cam_from_world_to_opengl_c2w(look_at(centre, target))
    np.testing.assert_allclose(c2w[:3, 3], centre, atol=1e-12)
    forward = (target - centre) / np.linalg.norm(target - centre)
    np.testing.assert_allclose(c2w[:3, 2], -forward, atol=1e-12)  # looks down -z
    assert c2w[2, 1] > 0  # camera y is up (world z up)
    # against pycolmap: the OpenGL c2w is pycolmap's cam_from_world inverted, y and z columns negated
    pc = rigid_to_pycolmap(look_at(centre, target))
    M = np.eye(4)
    M[:3] = np.asarray(pc.inverse().matrix())
    M[:3, 1:3] *= -1
    np.testing.assert_allclose(c2w, M, atol=1e-12)


def test_tum_pose_round_trip_and_against_pycolmap(rng):
    for _ in range(5):
        pose = _random_pose(rng)
        row = cam_from_world_to_tum(pose)
        assert row.shape == (7,) and row[6] >= 0
        np.testing.assert_allclose(tum_to_cam_from_world(row).matrix(), pose.matrix(), atol=1e-12)
        # tx ty tz is the camera centre; qx qy qz qw is pycolmap's (xyzw) world_from_cam rotation
        np.testing.assert_allclose(row[:3], pose.centre(), atol=1e-12)
        q = np.asarray(rigid_to_pycolmap(pose).inverse().rotation.quat)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(row[3:], q, atol=1e-12)
        np.testing.assert_allclose(SciRot.from_quat(row[3:]).as_matrix(), pose.R.T, atol=1e-12)


def test_nerfstudio_principal_point_is_colmaps():
    """A ray through pixel (u + 0.5, v + 0.5) with COLMAP's cx, cy hits what pycolmap projects there."""
    assert COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT == 0.0
    cam = pinhole_camera().to_pycolmap()
    fx, fy, cx, cy = cam.params
    u, v = 100, 37  # pixel indices; nerfstudio's ray goes through the cell centre
    ray = np.array([(u + 0.5 - (cx + COLMAP_TO_NERFSTUDIO_PIXEL_SHIFT)) / fx, (v + 0.5 - cy) / fy, 1.0])
    np.testing.assert_allclose(cam.img_from_cam(ray[None])[0], [u + 0.5, v + 0.5], atol=1e-9)
