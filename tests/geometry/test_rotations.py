"""Tests of prago_cli.geometry.rotations (and Rigid3) against closed forms, scipy and each other."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as SciRot

from prago_cli.geometry.rigid import Rigid3, relative_pose
from prago_cli.geometry.rotations import (
    angle_between,
    canonical_quat,
    chordal_mean,
    geodesic_l1_mean,
    matrix_to_quat,
    project_to_so3,
    quat_multiply,
    quat_to_matrix,
    random_rotation,
    rotation_angle,
    cross3,
    skew,
    so3_exp,
    so3_log,
)


def _is_rotation(R: np.ndarray, tol: float = 1e-10) -> bool:
    R = np.asarray(R)
    eye = np.broadcast_to(np.eye(3), R.shape)
    return bool(np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=tol) and np.allclose(np.linalg.det(R), 1.0, atol=tol))


def _random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


# ----------------------------------------------------------------------------------- exp / log


def test_skew_is_the_cross_product(rng):
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(skew(a), -skew(a).T)


def test_so3_exp_matches_scipy(rng):
    w = rng.normal(size=(20, 3))
    np.testing.assert_allclose(so3_exp(w), SciRot.from_rotvec(w).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("theta", [0.3, 1.0, 2.0, 3.0])
def test_so3_log_exp_round_trip_generic_angles(rng, theta):
    w = _random_axes(rng, 10) * theta
    R = so3_exp(w)
    assert _is_rotation(R)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-10)
    np.testing.assert_allclose(rotation_angle(R), theta, atol=1e-10)


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-9, 1e-7, 1e-5, 1e-3])
def test_so3_round_trip_near_zero(rng, theta):
    w = _random_axes(rng, 5) * theta
    R = so3_exp(w)
    assert _is_rotation(R, tol=1e-12)
    np.testing.assert_allclose(R, SciRot.from_rotvec(w).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-12 + 1e-6 * theta)


def _check_near_pi(rng, eps, tol):
    theta = np.pi - eps
    w = _random_axes(rng, 6) * theta
    R = so3_exp(w)
    w2 = so3_log(R)
    np.testing.assert_allclose(np.linalg.norm(w2, axis=1), theta, atol=tol)
    # the matrix must come back (at exactly pi, w and -w are the same rotation)
    np.testing.assert_allclose(so3_exp(w2), R, atol=tol)
    if eps >= 1e-8:  # the sign of the axis is defined (and recoverable) away from pi
        np.testing.assert_allclose(w2, w, atol=tol)


@pytest.mark.parametrize("eps", [0.0, 1e-9, 1e-7, 5e-7, 1e-4, 1e-3, 1e-2])
def test_so3_round_trip_near_pi(rng, eps):
    _check_near_pi(rng, eps, tol=1e-6)


@pytest.mark.parametrize("eps", [1.5e-6, 3e-6, 1e-5])
def test_so3_round_trip_just_above_the_near_pi_switch(rng, eps):
    _check_near_pi(rng, eps, tol=1e-7)


def test_so3_log_pi_about_coordinate_axes():
    for k in range(3):
        w = np.zeros(3)
        w[k] = np.pi
        R = so3_exp(w)
        v = so3_log(R)
        assert abs(abs(v[k]) - np.pi) < 1e-9
        np.testing.assert_allclose(np.delete(v, k), 0.0, atol=1e-9)


def test_so3_batched_shapes(rng):
    w = rng.normal(size=(4, 5, 3))
    R = so3_exp(w)
    assert R.shape == (4, 5, 3, 3)
    assert so3_log(R).shape == (4, 5, 3)
    np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-10)


def test_angle_between(rng):
    R = random_rotation(rng)
    w = _random_axes(rng, 1)[0] * 0.7
    assert angle_between(R, R @ so3_exp(w)) == pytest.approx(0.7, abs=1e-12)
    assert angle_between(R, so3_exp(w) @ R) == pytest.approx(0.7, abs=1e-12)
    assert angle_between(R, R) == pytest.approx(0.0, abs=1e-7)


def test_random_rotation_is_a_rotation(rng):
    assert _is_rotation(random_rotation(rng))
    Rs = random_rotation(rng, 50)
    assert Rs.shape == (50, 3, 3) and _is_rotation(Rs)


# ----------------------------------------------------------------------------------- quaternions


def test_quat_to_matrix_matches_scipy(rng):
    q = rng.normal(size=(30, 4))  # unnormalised on purpose
    R = quat_to_matrix(q)
    q_xyzw = np.c_[q[:, 1:], q[:, :1]]
    np.testing.assert_allclose(R, SciRot.from_quat(q_xyzw).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(-q), R, atol=1e-12)  # double cover


def test_quaternion_known_values():
    # 90 degrees about z: w = cos 45, z = sin 45
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(quat_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(np.eye(3)), [1, 0, 0, 0], atol=1e-15)


def test_matrix_quat_round_trip_and_canonical(rng):
    q = canonical_quat(rng.normal(size=(200, 4)))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q2 = matrix_to_quat(quat_to_matrix(q))
    assert np.all(q2[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q2, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(q2, q, atol=1e-10)
    R = random_rotation(rng, 50)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_matrix_to_quat_negative_trace_branches(rng, axis):
    """Rotations near 180 degrees about each axis exercise the three trace < 0 branches."""
    w = np.zeros(3)
    w[axis] = np.pi - 0.05
    w += rng.normal(scale=0.02, size=3)
    R = so3_exp(w)
    assert np.trace(R) < 0
    q = matrix_to_quat(R)
    assert q[0] >= 0
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    ref = SciRot.from_matrix(R).as_quat()  # xyzw
    ref = canonical_quat(np.r_[ref[3], ref[:3]])
    np.testing.assert_allclose(q, ref, atol=1e-12)


def test_matrix_to_quat_batched_shape(rng):
    R = random_rotation(rng, 6).reshape(2, 3, 3, 3)
    q = matrix_to_quat(R)
    assert q.shape == (2, 3, 4)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)


def test_canonical_quat_flips_negative_w_only():
    q = np.array([[-0.5, 0.5, 0.5, 0.5], [0.5, -0.5, 0.5, 0.5]])
    out = canonical_quat(q)
    np.testing.assert_allclose(out, [[0.5, -0.5, -0.5, -0.5], [0.5, -0.5, 0.5, 0.5]])
    assert q[0, 0] == -0.5  # input untouched


def test_hamilton_product_matches_matrix_product(rng):
    q = rng.normal(size=(25, 4))
    r = rng.normal(size=(25, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(q, r)), quat_to_matrix(q) @ quat_to_matrix(r), atol=1e-12)
    # unit norm is preserved and the identity is neutral
    np.testing.assert_allclose(np.linalg.norm(quat_multiply(q, r), axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_multiply(q, np.array([1.0, 0, 0, 0])), q, atol=1e-15)
    # Hamilton, not JPL: i * j = k
    np.testing.assert_allclose(quat_multiply(np.array([0, 1.0, 0, 0]), np.array([0, 0, 1.0, 0])), [0, 0, 0, 1.0])


# ----------------------------------------------------------------------------------- means / projection


def test_chordal_mean_of_identical_rotations(rng):
    R = random_rotation(rng)
    np.testing.assert_allclose(chordal_mean(np.stack([R] * 4)), R, atol=1e-12)
    np.testing.assert_allclose(geodesic_l1_mean(np.stack([R] * 4)), R, atol=1e-9)


def test_geodesic_l1_mean_robust_to_an_outlier(rng):
    R0 = random_rotation(rng)
    noise = so3_exp(rng.normal(scale=np.deg2rad(1.0) / np.sqrt(3), size=(9, 3)))
    inliers = R0 @ noise
    outlier = R0 @ so3_exp(np.array([0.0, np.deg2rad(120.0), 0.0]))
    Rs = np.concatenate([inliers, outlier[None]])
    err_l1 = np.degrees(angle_between(geodesic_l1_mean(Rs), R0))
    err_l2 = np.degrees(angle_between(chordal_mean(Rs), R0))
    err_inliers = np.degrees(angle_between(geodesic_l1_mean(inliers), R0))
    assert err_l1 < 1.0
    assert err_l1 < err_inliers + 0.5
    assert err_l2 > 3 * err_l1  # the L2 mean is dragged by the outlier
    # a zero weight removes the outlier altogether
    w = np.r_[np.ones(9), 0.0]
    np.testing.assert_allclose(geodesic_l1_mean(Rs, w), geodesic_l1_mean(inliers), atol=1e-6)


def test_project_to_so3(rng):
    R = random_rotation(rng, 10)
    np.testing.assert_allclose(project_to_so3(R), R, atol=1e-12)  # idempotent on rotations
    M = R + rng.normal(scale=0.05, size=R.shape)
    P = project_to_so3(M)
    assert _is_rotation(P)
    # closest in Frobenius norm: no nearby rotation is closer
    for k in range(3):
        d0 = np.linalg.norm(P[k] - M[k])
        for _ in range(20):
            Q = P[k] @ so3_exp(rng.normal(scale=0.01, size=3))
            assert np.linalg.norm(Q - M[k]) >= d0 - 1e-12
    # a scaled rotation projects back onto it
    np.testing.assert_allclose(project_to_so3(3.0 * R[0]), R[0], atol=1e-12)


def test_project_to_so3_fixes_reflections(rng):
    R = random_rotation(rng)
    M = R @ np.diag([1.0, 1.0, -1.0])  # det -1
    P = project_to_so3(M)
    assert _is_rotation(P)
    assert np.linalg.det(P) == pytest.approx(1.0)


# ----------------------------------------------------------------------------------- Rigid3


def test_rigid3_inverse_composition_and_centre(rng):
    a = Rigid3(random_rotation(rng), rng.normal(size=3))
    b = Rigid3(random_rotation(rng), rng.normal(size=3))
    X = rng.normal(size=(5, 3))
    np.testing.assert_allclose((a * b).apply(X), a.apply(b.apply(X)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(a.apply(X)), X, atol=1e-12)
    np.testing.assert_allclose(a.apply(a.centre()), 0.0, atol=1e-12)  # the centre maps to the camera origin
    np.testing.assert_allclose(Rigid3.from_matrix(a.matrix()).R, a.R)
    np.testing.assert_allclose((a.matrix() @ np.r_[X[0], 1.0])[:3], a.apply(X[0]), atol=1e-12)
    rel = relative_pose(a, b)  # cam2_from_cam1 = b * a^-1
    np.testing.assert_allclose(rel.apply(a.apply(X)), b.apply(X), atol=1e-12)


@pytest.mark.parametrize("shape_a, shape_b", [((50, 3), (50, 3)), ((7, 1, 3), (1, 40, 3)), ((3,), (3,))])
def test_cross3_is_np_cross_to_the_last_bit(rng, shape_a, shape_b):
    a, b = rng.normal(size=shape_a), rng.normal(size=shape_b)
    np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))
