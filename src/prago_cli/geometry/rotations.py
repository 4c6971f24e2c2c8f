"""Rotation helpers (numpy).

Conventions used everywhere in prago:

* rotation matrices act on column vectors: ``x_b = R_b_from_a @ x_a``;
* quaternions are Hamilton, scalar first ``[w, x, y, z]`` (as PoserNet and COLMAP's files), with
  ``w >= 0`` after :func:`canonical_quat`. pycolmap's ``Rotation3d`` uses ``[x, y, z, w]``: the
  conversion lives in :mod:`prago_cli.io.conventions`, nowhere else.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix, ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (..., 3) arrays (broadcast): the same products and differences, so the same values to
    the last bit, without ``np.cross``'s axis handling, which cost most of the rotation hypotheses' scoring
    (4.5 of 9.4 s of :func:`prago_cli.stages.two_view.translation_given_rotation` on 30 fox images)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Axis-angle vector(s) (..., 3) -> rotation matrices (..., 3, 3) (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle vectors (..., 3), angle in [0, pi].

    The angle comes from ``atan2(|v|/2, (tr - 1)/2)`` (``v`` the antisymmetric part), accurate over the
    whole range where ``arccos`` of the trace loses digits near 0 and pi; close to pi the axis is taken
    from the symmetric part instead.
    """
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin2 = np.linalg.norm(v, axis=-1)  # 2 sin(theta)
    cos = (tr - 1.0) / 2.0
    theta = np.arctan2(sin2 / 2.0, cos)
    out = np.empty(R.shape[:-2] + (3,))
    small = sin2 < 1e-12
    scale = np.where(small, 0.5, theta / np.where(small, 1.0, sin2))
    out[...] = v * scale[..., None]
    # Near pi the antisymmetric part carries no usable axis: recover it from the symmetric part.
    near_pi = (theta > np.pi - 1e-3)
    if np.any(near_pi):
        Rp = R[near_pi]
        th = theta[near_pi]
        vk_all = v[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.eye(3) * np.cos(th)[:, None, None]
        B = B / (1.0 - np.cos(th))[:, None, None]  # = a a^T for axis a
        axes = np.empty((Rp.shape[0], 3))
        for k in range(Rp.shape[0]):
            d = np.diag(B[k])
            c = int(np.argmax(d))
            a = B[k][:, c] / np.sqrt(max(d[c], 1e-300))
            if np.dot(a, vk_all[k]) < 0:  # the antisymmetric part still fixes the sign where informative
                a = -a
            axes[k] = a / np.linalg.norm(a)
        out[near_pi] = axes * th[:, None]
    return out


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (radians) of rotation matrices (..., 3, 3)."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def angle_between(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic distance (radians) between rotation matrices, broadcast over leading axes."""
    return rotation_angle(np.swapaxes(R1, -1, -2) @ R2)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to each 3x3 matrix (..., 3, 3), via SVD with det correction."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(M.shape[:-2] + (3,))
    D[..., 0] = 1.0
    D[..., 1] = 1.0
    D[..., 2] = d
    return U @ (D[..., :, None] * Vt)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[w, x, y, z]`` (..., 4), normalised first, -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> quaternions ``[w, x, y, z]`` with ``w >= 0``.

    scipy's ``Rotation.from_matrix`` (Shepperd's method, vectorised; ``bench/bench_vs_pycolmap.py``, row
    "quaternions": the same quaternions to 1e-15 as prago's former per-matrix loop, several times faster).
    scipy writes ``[x, y, z, w]``: reordered here.
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    q_xyzw = Rotation.from_matrix(flat).as_quat()
    out = canonical_quat(q_xyzw[:, [3, 0, 1, 2]])
    return out.reshape(R.shape[:-2] + (4,))


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Flip quaternions ``[w, x, y, z]`` to the ``w >= 0`` half of the double cover."""
    q = np.array(q, dtype=float, copy=True)
    neg = q[..., 0] < 0
    q[neg] = -q[neg]
    return q


def quat_multiply(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Hamilton product ``q * r`` for ``[w, x, y, z]`` quaternions (..., 4)."""
    w1, x1, y1, z1 = np.moveaxis(np.asarray(q, float), -1, 0)
    w2, x2, y2, z2 = np.moveaxis(np.asarray(r, float), -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly distributed rotation matrix (3, 3), or n of them (n, 3, 3)."""
    m = 1 if n is None else n
    q = rng.normal(size=(m, 4))
    R = quat_to_matrix(q)
    return R[0] if n is None else R


def chordal_mean(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted chordal L2 mean of rotations (k, 3, 3)."""
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, float)
    return project_to_so3(np.tensordot(w, Rs, axes=1))


def geodesic_l1_mean(Rs: np.ndarray, weights: np.ndarray | None = None, iters: int = 50) -> np.ndarray:
    """Robust (geodesic L1, Weiszfeld) mean of rotations (k, 3, 3), started at the chordal mean."""
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, float)
    R = chordal_mean(Rs, w)
    for _ in range(iters):
        v = so3_log(np.swapaxes(R, -1, -2)[None] @ Rs)  # residuals in the tangent space at R
        d = np.linalg.norm(v, axis=-1)
        inv = w / np.maximum(d, 1e-9)
        step = (inv[:, None] * v).sum(0) / inv.sum()
        R = R @ so3_exp(step)
        if np.linalg.norm(step) < 1e-12:
            break
    return R
