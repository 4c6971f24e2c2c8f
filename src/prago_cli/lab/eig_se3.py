"""EIG-SE3: spectral synchronisation of rotations and rigid motions (Arrigoni, Rossi, Fusiello), a baseline.

Conventions: absolute poses are ``cam_from_world`` (w2c) ``M_i = [R_i t_i; 0 1]``; an edge ``(i, j)``
carries ``cam_j_from_cam_i`` (prago's and PoserNet's ``cam2_from_cam1``), ``T_ij = M_j M_i^-1``,
rotation ``R_ij = R_j R_i^T``.

Rotations (:func:`eig_rotations`): the 3n x 3n matrix ``Z`` has identity diagonal blocks and, per edge,
block ``(j, i) = w R_ij`` and ``(i, j) = w R_ij^T``. Without noise ``Z X = D X`` for ``X = [R_1; ...; R_n]``
and ``D = diag(sum of weights + 1) (x) I_3``, so X spans the top eigenspace of ``D^-1 Z``; it is similar to
the symmetric ``D^-1/2 Z D^-1/2``, whose top three eigenvectors ``V`` give ``X = D^-1/2 V``. Each 3x3
block is projected onto SO(3) (the sign of ``X`` is chosen so that most blocks have a positive
determinant) and the gauge is fixed by ``R_ref = I``.

Rigid motions (:func:`eig_se3`): the same with 4x4 blocks ``(j, i) = T_ij``, ``(i, j) = T_ij^-1``. ``Z`` is
not symmetric: the four eigenvectors of ``D^-1 Z`` with the largest real eigenvalues (real parts) form
``U`` (4n x 4); ``X = U U_ref^-1`` makes the reference block the identity, then each block gives
``R_i = proj_SO3(B[:3, :3])`` and ``t_i = B[:3, 3] / B[3, 3]``. The reference is the camera whose block of
``U`` is best conditioned (the first camera unless its block is nearly singular; a singular block is
handled with the pseudo-inverse). EIG-SE3 needs relative
translations with a consistent metric scale: 5-point translations are unit vectors, so callers pass the
norms (ground truth: an oracle, say so) or use rotations only plus BATA.

Closed form and not robust: one twisted pair (a 180-degree rotation error) pulls every camera, which is why
the paper reports 25 degrees for EIG-SE3 on raw inputs.
"""

from __future__ import annotations

import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import project_to_so3

__all__ = ["eig_rotations", "eig_se3"]


def _check_edges(n: int, edges: np.ndarray) -> np.ndarray:
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if n < 1:
        raise ValueError("need at least one camera")
    if len(edges) and (edges.min() < 0 or edges.max() >= n or np.any(edges[:, 0] == edges[:, 1])):
        raise ValueError(f"edges must join two different cameras among 0..{n - 1}")
    return edges


def eig_rotations(n: int, edges: np.ndarray, rel: np.ndarray, weights: np.ndarray | None = None, ref: int = 0) -> np.ndarray:
    """Spectral rotation averaging.

    Args:
        n: number of cameras (the graph should be connected; isolated cameras come out arbitrary).
        edges: (E, 2) camera pairs ``(i, j)``.
        rel: (E, 3, 3) rotations of ``cam_j_from_cam_i``.
        weights: (E,) optional non-negative edge weights (default 1).
        ref: camera whose rotation is the identity (the gauge).

    Returns:
        (n, 3, 3) ``cam_from_world`` rotations.
    """
    edges = _check_edges(n, edges)
    rel = np.asarray(rel, dtype=np.float64).reshape(-1, 3, 3)
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    Z = np.zeros((n, n, 3, 3))
    Z[np.arange(n), np.arange(n)] = np.eye(3)
    for (i, j), R, wk in zip(edges, rel, w):
        Z[j, i] += wk * R
        Z[i, j] += wk * R.T
    deg = np.ones(n)
    np.add.at(deg, edges[:, 0], w)
    np.add.at(deg, edges[:, 1], w)
    Zm = Z.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
    s = 1.0 / np.sqrt(np.repeat(deg, 3))
    S = s[:, None] * Zm * s[None, :]
    S = 0.5 * (S + S.T)
    _vals, vecs = np.linalg.eigh(S)
    X = (s[:, None] * vecs[:, -3:]).reshape(n, 3, 3)
    if np.sum(np.linalg.det(X) > 0) < n / 2.0:
        X = -X
    R = project_to_so3(X * np.sqrt(n))
    return R @ R[ref].T


def eig_se3(n: int, edges: np.ndarray, rel: list[Rigid3], weights: np.ndarray | None = None,
            translation_norms: np.ndarray | None = None, ref: int | None = None) -> list[Rigid3]:
    """Spectral synchronisation of rigid motions.

    Args:
        edges: (E, 2) camera pairs ``(i, j)``.
        rel: E poses ``cam_j_from_cam_i`` with metric translations (or unit ones rescaled by ``translation_norms``).
        weights: (E,) optional edge weights (default 1).
        translation_norms: (E,) optional: each edge's translation is rescaled to this length first.
        ref: gauge camera (``cam_from_world = I``); default the first camera, or the best-conditioned
            block of the eigenvectors when the first is nearly singular.

    Returns:
        n ``cam_from_world`` poses.
    """
    edges = _check_edges(n, edges)
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    Z = np.zeros((n, n, 4, 4))
    Z[np.arange(n), np.arange(n)] = np.eye(4)
    for k, ((i, j), T) in enumerate(zip(edges, rel)):
        t = np.asarray(T.t, dtype=np.float64)
        if translation_norms is not None:
            t = t / max(float(np.linalg.norm(t)), 1e-300) * float(translation_norms[k])
        M = Rigid3(np.asarray(T.R, dtype=np.float64), t).matrix()
        Z[j, i] += w[k] * M
        Z[i, j] += w[k] * Rigid3(M[:3, :3], M[:3, 3]).inverse().matrix()
    deg = np.ones(n)
    np.add.at(deg, edges[:, 0], w)
    np.add.at(deg, edges[:, 1], w)
    Zm = Z.transpose(0, 2, 1, 3).reshape(4 * n, 4 * n)
    A = Zm / np.repeat(deg, 4)[:, None]
    vals, vecs = np.linalg.eig(A)
    top = np.argsort(-vals.real, kind="stable")[:4]
    U = vecs[:, top].real.reshape(n, 4, 4)
    cond = np.array([np.linalg.cond(U[k]) for k in range(n)])
    if ref is None:
        ref = 0 if cond[0] < 1e8 else int(np.argmin(cond))
    try:
        X = U @ np.linalg.inv(U[ref])
    except np.linalg.LinAlgError:  # a degenerate spectrum: the pseudo-inverse still fixes a gauge
        X = U @ np.linalg.pinv(U[ref])
    out = []
    for B in X:
        s = B[3, 3] if abs(B[3, 3]) > 1e-12 else 1e-12
        B = B / s  # homogeneous normalisation
        out.append(Rigid3(project_to_so3(B[:3, :3]), B[:3, 3].copy()))
    return out
