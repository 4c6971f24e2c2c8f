"""Stage 6: translation averaging with BATA (Zhuang, Cheong, Lee, CVPR 2018), run to convergence.

Observations are unit world directions ``v_ij`` of ``c_i - c_j`` (camera centres), obtained from an
edge's ``cam_j_from_cam_i`` translation and the averaged rotation of camera j:
``v_ij = R_j^T t_ij`` (since ``t_ij = R_j (c_i - c_j)``). BATA minimises the bilinear cost
``sum w_ij |d_ij (c_i - c_j) - v_ij|^2`` over centres and per-edge inverse scales ``d_ij >= 0``,
whose residual at the optimal ``d_ij`` is ``sin`` of the angle between ``c_i - c_j`` and ``v_ij``
(bounded, baseline-independent). Start: a least-unsquared-deviations solve in centres and scales jointly
(equality constraints fix translation and scale, L1 reweighting); then IRLS with a Huber-type
weight ``min(1, delta / r)``. A camera seen through a single edge is only fixed up to its distance
along that ray: :func:`weakly_constrained` reports such cameras.

Entry points: :func:`position_cameras` (what ``prago run`` calls: the pairs' directions re-estimated with
the averaged rotations, the fallbacks, BATA, then the point-based positioning), :func:`average_translations`
(BATA alone) and :func:`refine_positions_with_points`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from prago_cli.geometry.laplacian import block_laplacian
from prago_cli.types import CameraSpec, ImageFeatures, PairGeometry, StrChoice


# Graphs of at least this many cameras are solved with sparse matrices; smaller ones densely, as every recorded
# result on 5-30 images was computed (the same math: the two agree to round-off).
SPARSE_MIN_CAMERAS = 64

# LUD start: the squared residual is smoothed by this before the inverse square root of its weight
LUD_SMOOTHING = 1e-6
# BATA's centre solve: a ridge of this times the mean diagonal keeps a graph with a loose camera solvable
BATA_RIDGE = 1e-9


class BataSolver(StrChoice):
    AUTO = "auto"  # lm from SPARSE_MIN_CAMERAS cameras on, alternation below (as every recorded 5-30 image result)
    ALTERNATION = "alternation"  # BATA's own: scales, then centres, inner_iters times per reweighting step
    LM = "lm"  # Levenberg-Marquardt in centres and scales jointly, the scales eliminated per edge


@dataclass(frozen=True)
class BataConfig:
    init_iters: int = 10  # LUD initialisation reweighting steps
    outer_iters: int = 200  # robust reweighting steps (upper bound; stops at convergence)
    inner_iters: int = 10  # scale updates per reweighting step (alternation)
    robust_threshold: float = 0.1  # Huber-type threshold on the sine residual
    tol: float = 1e-7  # relative change of the centres at convergence (alternation)
    weight_by_support: bool = False  # multiply the robust weights by the edge weights
    solver: BataSolver = BataSolver.AUTO  # auto: lm on graphs of SPARSE_MIN_CAMERAS cameras or more | alternation | lm
    lm_tol: float = 1e-10  # relative decrease of the robust cost at convergence (lm)


def edge_directions(rotations: np.ndarray, edges: np.ndarray, t_rel: np.ndarray) -> np.ndarray:
    """World directions of ``c_i - c_j`` from ``cam_j_from_cam_i`` translations: ``v_ij = R_j^T t_ij``, unit."""
    v = np.einsum("eba,eb->ea", rotations[edges[:, 1]], t_rel)
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def _incidence(n: int, edges: np.ndarray) -> np.ndarray:
    """(3E, 3n) matrix A with ``(A c)_e = c_i - c_j``."""
    E = len(edges)
    A = np.zeros((3 * E, 3 * n))
    for e, (i, j) in enumerate(edges):
        A[3 * e : 3 * e + 3, 3 * i : 3 * i + 3] = np.eye(3)
        A[3 * e : 3 * e + 3, 3 * j : 3 * j + 3] = -np.eye(3)
    return A


def _lud_init_sparse(n: int, edges: np.ndarray, v: np.ndarray, iters: int) -> np.ndarray:
    """:func:`_lud_init` for large graphs: the same minimiser with each scale eliminated in closed form.

    For fixed centres the best scale is ``s_e = v_e . (c_i - c_j)``, which leaves the residual
    ``(I - v_e v_e^T)(c_i - c_j)``: the normal equations become a 3n x 3n block Laplacian (sparse, linear in the
    edges) instead of the (3n + E)-square system in centres and scales, under the same two constraints.
    """
    from scipy.sparse import bmat, csr_matrix, identity
    from scipy.sparse.linalg import splu

    E = len(edges)
    proj = np.eye(3)[None] - v[:, :, None] * v[:, None, :]  # (E, 3, 3), idempotent: G^T G = G
    Cs = np.zeros((n, 3))  # sum_e v_e . (c_i - c_j) as a row over the centres
    np.add.at(Cs, edges[:, 0], v)
    np.add.at(Cs, edges[:, 1], -v)
    C = csr_matrix(np.vstack([Cs.reshape(1, -1), np.tile(np.eye(3), (1, n))]))
    d = np.r_[float(E), 0.0, 0.0, 0.0]
    w = np.ones(E)
    x = np.zeros(3 * n)
    ei, ej = edges[:, 0], edges[:, 1]
    for _ in range(max(1, iters)):
        H = block_laplacian(n, edges, w[:, None, None] * proj) + 1e-12 * identity(3 * n, format="csc")
        K = bmat([[2 * H, C.T], [C, None]], format="csc")
        x = splu(K).solve(np.r_[np.zeros(3 * n), d])[: 3 * n]
        c = x.reshape(n, 3)
        r = np.linalg.norm(np.einsum("eab,eb->ea", proj, c[ei] - c[ej]), axis=1)
        w = 1.0 / np.sqrt(r**2 + LUD_SMOOTHING)
    return x.reshape(n, 3)


def _lud_init(n: int, edges: np.ndarray, v: np.ndarray, iters: int) -> np.ndarray:
    """LUD-style start, solved jointly in centres and scales.

    ``min sum_e w_e |(c_i - c_j) - s_e v_e|^2`` over centres and scales (linear in both), subject to
    ``sum_e v_e.(c_i - c_j) = E`` (scale) and ``sum c = 0`` (translation), with the weights
    reweighted towards least unsquared deviations ``w_e = (|r_e|^2 + 1e-6)^(-1/2)``. Solving for both
    unknowns at once converges in a few steps where BATA's alternation (random scales, then centres,
    then scales) needs hundreds.
    """
    E = len(edges)
    A = _incidence(n, edges)
    V = np.zeros((3 * E, E))
    for e in range(E):
        V[3 * e : 3 * e + 3, e] = -v[e]
    M = np.hstack([A, V])  # residual = M @ [c; s]
    Cs = np.r_[(v.reshape(-1)[:, None] * A).reshape(E, 3, 3 * n).sum(1).sum(0), np.zeros(E)]
    Cc = np.hstack([np.tile(np.eye(3), (1, n)), np.zeros((3, E))])
    C = np.vstack([Cs[None], Cc])
    d = np.r_[float(E), 0.0, 0.0, 0.0]
    w = np.ones(E)
    nv = M.shape[1]
    x = np.zeros(nv)
    for _ in range(max(1, iters)):
        W = np.repeat(w, 3)
        H = M.T @ (W[:, None] * M) + 1e-12 * np.eye(nv)
        K = np.block([[2 * H, C.T], [C, np.zeros((4, 4))]])
        x = np.linalg.lstsq(K, np.r_[np.zeros(nv), d], rcond=None)[0][:nv]
        r = np.linalg.norm((M @ x).reshape(E, 3), axis=1)
        w = 1.0 / np.sqrt(r**2 + LUD_SMOOTHING)
    return x[: 3 * n].reshape(n, 3)


def _centre_solver(n: int, edges: np.ndarray, ref: int, sparse: bool):
    """``solve(weights, edge_rhs)``: BATA's centre update, the (n, 3) centres (``ref`` at the origin) minimising
    ``sum_e weights_e |c_i - c_j - edge_rhs_e / weights_e|^2`` through the Laplacian ``B^T diag(weights) B`` plus
    a ridge of ``BATA_RIDGE`` times its mean diagonal. Dense, or with the graph's fixed sparse pattern
    (:class:`~prago_cli.geometry.laplacian.SparseLaplacian`)."""
    E = len(edges)
    keep = np.arange(n) != ref
    if sparse:
        from prago_cli.geometry.laplacian import SparseLaplacian

        lap = SparseLaplacian(n, edges, ref)
        touches_ref = (edges[:, 0] == ref) | (edges[:, 1] == ref)

        def solve_sparse(weights: np.ndarray, edge_rhs: np.ndarray) -> np.ndarray:
            b = np.zeros((n, 3))
            np.add.at(b, edges[:, 0], edge_rhs)
            np.add.at(b, edges[:, 1], -edge_rhs)
            trace = 2.0 * float(np.sum(weights)) - float(np.sum(weights[touches_ref]))  # of the reduced Laplacian
            return lap.solve(weights, b, ridge=BATA_RIDGE * max(trace / (n - 1), 1e-12))

        return solve_sparse
    B = np.zeros((E, n))  # incidence: (B c)_e = c_i - c_j
    B[np.arange(E), edges[:, 0]] = 1.0
    B[np.arange(E), edges[:, 1]] = -1.0
    Bk = B[:, keep]
    eye = np.eye(n - 1)

    def solve_dense(weights: np.ndarray, edge_rhs: np.ndarray) -> np.ndarray:
        Lr = Bk.T @ (weights[:, None] * Bk)
        Lr += BATA_RIDGE * max(float(np.trace(Lr)) / (n - 1), 1e-12) * eye
        rhs = Bk.T @ edge_rhs
        c = np.zeros((n, 3))
        try:
            c[keep] = np.linalg.solve(Lr, rhs)
        except np.linalg.LinAlgError:
            c[keep] = np.linalg.lstsq(Lr, rhs, rcond=None)[0]
        return c

    return solve_dense


def bata_residuals(centres: np.ndarray, edges: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(E,) residuals ``|d_ij (c_i - c_j) - v_ij|`` at the optimal ``d_ij >= 0`` (the sine of the angle, or 1)."""
    diff = centres[edges[:, 0]] - centres[edges[:, 1]]
    n2 = (diff**2).sum(1)
    dot = (diff * v).sum(1)
    d = np.where(dot > 0, dot / np.maximum(n2, 1e-300), 0.0)
    return np.linalg.norm(d[:, None] * diff - v, axis=1)


def average_translations(
    n: int,
    edges: np.ndarray,
    directions: np.ndarray,
    weights: np.ndarray | None = None,
    cfg: BataConfig = BataConfig(),
    seed: int = 0,
) -> np.ndarray:
    """Camera centres from world directions.

    Args:
        edges: (E, 2) camera indices ``(i, j)`` of a connected graph.
        directions: (E, 3) unit world directions of ``c_i - c_j`` (see :func:`edge_directions`).
        weights: (E,) optional edge weights (used when ``cfg.weight_by_support``).

    Returns:
        (n, 3) camera centres, centroid at the origin, mean edge length 1 (an arbitrary gauge).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    v = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if n == 1:
        return np.zeros((1, 3))
    if n == 2 and len(edges):
        c = np.zeros((2, 3))
        i, j = edges[0]
        c[i], c[j] = 0.5 * v[0], -0.5 * v[0]
        return c
    sparse = n >= SPARSE_MIN_CAMERAS
    c = (_lud_init_sparse if sparse else _lud_init)(n, edges, v, cfg.init_iters)
    E = len(edges)
    ref = int(np.argmax(np.bincount(edges.reshape(-1), minlength=n)))  # gauge: the best-connected camera
    c = c - c[ref]  # at the origin (recentred at the end)
    ei, ej = edges[:, 0], edges[:, 1]
    w_edge = np.ones(E)
    if weights is not None and cfg.weight_by_support:
        w_edge = np.asarray(weights, float) / np.mean(weights)
    solver = cfg.solver if cfg.solver != "auto" else ("lm" if sparse else "alternation")
    if solver == "lm":
        c = _bata_lm(n, edges, v, w_edge, c, ref, cfg)
    elif solver != "alternation":
        raise ValueError(f"unknown BATA solver {cfg.solver!r} (auto | alternation | lm)")
    solve = _centre_solver(n, edges, ref, sparse)
    for _ in range(cfg.outer_iters if solver == "alternation" else 0):
        r = bata_residuals(c, edges, v)
        w = w_edge * np.where(r <= cfg.robust_threshold, 1.0, cfg.robust_threshold / np.maximum(r, 1e-12))
        c_prev_outer = c.copy()
        for _ in range(cfg.inner_iters):
            diff = c[ei] - c[ej]
            dot = (diff * v).sum(1)
            d = np.where(dot > 0, dot / np.maximum((diff**2).sum(1), 1e-300), 0.0)
            # residual_e = d_e (c_i - c_j) - v_e: the normal equations are a Laplacian with weights
            # w_e d_e^2, the same for each axis, and right-hand sides B^T (w_e d_e v_e)
            c = solve(w * d * d, (w * d)[:, None] * v)
        scale = max(np.abs(c).max(), 1e-12)
        if np.abs(c - c_prev_outer).max() / scale < cfg.tol:
            break
    c = c - c.mean(0)
    lengths = np.linalg.norm(c[edges[:, 0]] - c[edges[:, 1]], axis=1)
    return c / max(float(np.mean(lengths)), 1e-12)


def _huber(r: np.ndarray, thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber costs ``r^2`` / ``2 thr r - thr^2`` of residuals and their reweighting ``min(1, thr / r)``."""
    cost = np.where(r <= thr, r**2, 2.0 * thr * r - thr**2)
    return cost, np.where(r <= thr, 1.0, thr / np.maximum(r, 1e-12))


def _bata_lm(n: int, edges: np.ndarray, v: np.ndarray, w_edge: np.ndarray, c: np.ndarray, ref: int,
             cfg: BataConfig) -> np.ndarray:
    """BATA's robust cost ``sum w_e huber(|d_e (c_i - c_j) - v_e|)`` minimised by Levenberg-Marquardt in centres
    and scales together (BATA's alternation of the two needs thousands of steps on a graph of a thousand cameras:
    the scales and the long-wavelength bends of the centres are coupled).

    At the best scale of each edge (``d_e = max(0, v_e . D_e) / |D_e|^2``, ``D_e = c_i - c_j``) the gradient in
    ``d_e`` vanishes, so eliminating ``d_e`` from the Gauss-Newton system (a 1 x 1 Schur complement per edge)
    leaves a block Laplacian in the centres with blocks ``w_e d_e^2 (I - D_e D_e^T / |D_e|^2)`` and gradient
    ``sum w_e d_e (d_e D_e - v_e)``; the robust weights are refreshed at every step (IRLS). An edge pointing
    the wrong way (``d_e = 0``) costs a constant 1 and moves nothing. The gauge: ``ref`` at the origin, and the
    scale (a null direction of the system, held by the damping) reset to a mean edge length of 1 after each step.
    Returns (n, 3) centres with ``ref`` at the origin.
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import splu

    ei, ej = edges[:, 0], edges[:, 1]
    keep = np.repeat(np.arange(n) != ref, 3)
    thr = cfg.robust_threshold

    def normalised(x: np.ndarray) -> np.ndarray:
        x = x - x[ref]
        return x / max(float(np.mean(np.linalg.norm(x[ei] - x[ej], axis=1))), 1e-12)

    def cost_of(x: np.ndarray) -> float:
        return float(np.sum(w_edge * _huber(bata_residuals(x, edges, v), thr)[0]))

    def linearise(x: np.ndarray):
        D = x[ei] - x[ej]
        n2 = np.maximum((D**2).sum(1), 1e-300)
        dot = (D * v).sum(1)
        d = np.where(dot > 0, dot / n2, 0.0)
        res = d[:, None] * D - v
        w = w_edge * _huber(np.linalg.norm(res, axis=1), thr)[1]
        blocks = (w * d * d)[:, None, None] * (np.eye(3)[None] - D[:, :, None] * D[:, None, :] / n2[:, None, None])
        g = np.zeros((n, 3))
        np.add.at(g, ei, (w * d)[:, None] * res)
        np.add.at(g, ej, -(w * d)[:, None] * res)
        H = block_laplacian(n, edges, blocks)[keep][:, keep]
        diag = H.diagonal()
        floor = BATA_RIDGE * max(float(diag.mean()), 1e-12)
        rhs = -g.reshape(-1)[keep]

        def step(lam: float) -> np.ndarray:
            dx = np.zeros(3 * n)
            dx[keep] = splu((H + diags(lam * diag + floor)).tocsc()).solve(rhs)
            return normalised(x + dx.reshape(n, 3))

        return step

    return levenberg_marquardt(normalised(np.asarray(c, dtype=np.float64)), linearise, cost_of, cfg.lm_tol, cfg.outer_iters)


def levenberg_marquardt(x, linearise, cost_of, tol: float, max_iters: int):
    """Levenberg-Marquardt's outer loop (BATA's LM solver and the point positioning share it).

    ``linearise(x)`` builds the normal equations at ``x`` and returns ``step(lam)``, the candidate of one damped
    step; a candidate of lower ``cost_of`` is taken and the damping lowered, else the damping raised and the
    step retried (``LM_MAX_RETRIES`` times, then the loop ends). Stops when the relative decrease is under ``tol``
    or after ``max_iters`` steps. Returns the last accepted ``x``."""
    cost = cost_of(x)
    lam = LM_INITIAL_DAMPING
    for _ in range(max_iters):
        step = linearise(x)
        converged = False
        for _attempt in range(LM_MAX_RETRIES):
            x_new = step(lam)
            new_cost = cost_of(x_new)
            if new_cost < cost:
                converged = (cost - new_cost) <= tol * max(cost, 1e-300)
                x, cost = x_new, new_cost
                lam = max(lam / LM_DAMPING_DOWN, LM_MIN_DAMPING)
                break
            lam *= LM_DAMPING_UP
        else:
            break
        if converged:
            break
    return x


def weakly_constrained(n: int, edges: np.ndarray) -> list[int]:
    """Cameras with a single edge: their distance along the ray is not fixed by directions alone."""
    deg = np.bincount(np.asarray(edges, dtype=np.int64).reshape(-1), minlength=n)
    return [int(k) for k in np.where(deg <= 1)[0]]


@dataclass(frozen=True)
class PointPositioningConfig:
    enabled: bool = True  # refine BATA's centres with point tracks, rotations fixed
    min_track_length: int = 3  # tracks through fewer cameras carry no scale information
    max_tracks: int = 1000  # the longest tracks (enough to fix every baseline; the cost grows with tracks)
    robust_threshold: float = 0.1  # Huber threshold on the chordal bearing residual (about 5.7 degrees)
    camera_edge_weight: float = 1.0  # weight of a camera-camera direction relative to one observation
    max_iters: int = 100  # Levenberg-Marquardt iterations (upper bound)
    # relative cost decrease at convergence (Ceres's default function tolerance). 1e-10 took 70 steps on bench_speed's 30
    # images (1.53 s) and ran to max_iters on 30 fox images (4.05 s); 1e-6 takes 0.50 s and 1.17 s, the centres
    # within 1.3e-5 and 7e-4 of the scene's mean camera distance
    tol: float = 1e-6


def _bearing_terms(delta: np.ndarray, v: np.ndarray, thr: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``v - delta/|delta|`` (K, 3), their Jacobians w.r.t. delta (K, 3, 3), Huber weights and costs."""
    norm = np.maximum(np.linalg.norm(delta, axis=1), 1e-12)
    u = delta / norm[:, None]
    r = v - u
    J = -(np.eye(3)[None] - u[:, :, None] * u[:, None, :]) / norm[:, None, None]
    e = np.linalg.norm(r, axis=1)
    w = np.where(e <= thr, 1.0, thr / np.maximum(e, 1e-12))
    cost = np.where(e <= thr, e**2, 2.0 * thr * e - thr**2)
    return r, J, w, cost


def refine_positions_with_points(
    rotations: np.ndarray,
    centres: np.ndarray,
    tracks: list[np.ndarray],
    bearings: list[np.ndarray],
    cam_edges: np.ndarray,
    cam_dirs: np.ndarray,
    cfg: PointPositioningConfig = PointPositioningConfig(),
) -> np.ndarray | None:
    """Camera centres from point tracks with the rotations held fixed, started at BATA's centres.

    BATA on camera-camera directions leaves sparse, nearly collinear view graphs badly conditioned
    (on TUM 8-image graphs: 0.24 m mean centre error even with ground-truth rotations); bearings to
    points seen by three or more cameras fix the scale of every baseline, as in GLOMAP's global
    positioning. Unknowns are the centres and the track points; each observation of point ``X`` by
    camera ``i`` contributes the residual ``R_i^T u - (X - c_i)/|X - c_i|`` (``u`` the unit bearing:
    the per-observation scale of GLOMAP's residual projected out, as BATA does), each camera-camera
    edge ``v_ij - (c_i - c_j)/|c_i - c_j|``, under a Huber loss. Levenberg-Marquardt with the points
    eliminated by a Schur complement; deterministic (unlike a multi-threaded solver).

    Args:
        rotations: (n, 3, 3) ``cam_from_world`` rotations, kept fixed.
        centres: (n, 3) start (BATA's centres).
        tracks: (L, 2) arrays of (local camera index, keypoint index).
        bearings: per camera (N, 3) unit bearing vectors of its keypoints, camera axes.
        cam_edges, cam_dirs: (E, 2) camera pairs and (E, 3) unit world directions of ``c_i - c_j``.

    Returns:
        (n, 3) centres (centroid 0, mean distance to it 1), or None with too few long tracks.
    """
    n = len(centres)
    order = sorted(range(len(tracks)), key=lambda k: (-len(tracks[k]), k))
    sel = [tracks[k] for k in order[: cfg.max_tracks] if len(tracks[k]) >= cfg.min_track_length]
    if n < 3 or len(sel) < 3:
        return None
    prob = _PositioningProblem(rotations, sel, bearings, cam_edges, cam_dirs, cfg)
    c = np.asarray(centres, dtype=np.float64).copy()

    def linearise(state):
        c0, X0 = state
        H = prob.normal_equations(c0, X0)

        def step(lam: float):
            dc, dX = prob.solve(H, lam)
            return c0 + dc, X0 + dX

        return step

    c, X = levenberg_marquardt((c, prob.triangulate(c)), linearise, lambda state: prob.cost(*state), cfg.tol, cfg.max_iters)
    if not np.all(np.isfinite(c)):
        return None
    c = c - c.mean(0)
    return c / max(float(np.linalg.norm(c, axis=1).mean()), 1e-12)


# Levenberg-Marquardt of :func:`refine_positions_with_points`: the start, the step down after an accepted step,
# the step up after a rejected one, its floor, and the rejected steps tried before giving up
LM_INITIAL_DAMPING = 1e-3
LM_DAMPING_DOWN = 3.0
LM_DAMPING_UP = 5.0
LM_MIN_DAMPING = 1e-9
LM_MAX_RETRIES = 10


class _PositioningProblem:
    """The least-squares problem of :func:`refine_positions_with_points`: observations, costs, the normal
    equations and one damped step with the points eliminated (Schur complement)."""

    def __init__(self, rotations, sel, bearings, cam_edges, cam_dirs, cfg: PointPositioningConfig):
        self.cfg = cfg
        self.n = len(rotations)
        self.obs_pt = np.concatenate([np.full(len(t), p) for p, t in enumerate(sel)])
        self.obs_cam = np.concatenate([t[:, 0] for t in sel]).astype(np.int64)
        obs_kp = np.concatenate([t[:, 1] for t in sel]).astype(np.int64)
        u = np.stack([bearings[c][k] for c, k in zip(self.obs_cam, obs_kp)])
        self.obs_dir = np.einsum("oba,ob->oa", rotations[self.obs_cam], u)  # world bearings
        self.P = len(sel)
        self.cam_edges = np.asarray(cam_edges, dtype=np.int64).reshape(-1, 2)
        self.cam_dirs = np.asarray(cam_dirs, dtype=np.float64).reshape(-1, 3)
        ref = int(np.argmax(np.bincount(self.obs_cam, minlength=self.n)))
        self.free = np.arange(self.n) != ref
        # pairs of observations of one point, for the Schur complement's camera-camera blocks
        starts = np.r_[0, np.cumsum([len(t) for t in sel])]
        pa, pb = [], []
        for p in range(self.P):
            idx = np.arange(starts[p], starts[p + 1])
            pa.append(np.repeat(idx, len(idx)))
            pb.append(np.tile(idx, len(idx)))
        self.pa, self.pb = np.concatenate(pa), np.concatenate(pb)

    def triangulate(self, c: np.ndarray) -> np.ndarray:
        """Least-squares intersection of the observation rays: ``sum (I - d d^T)(X - c) = 0``."""
        A = np.eye(3)[None] - self.obs_dir[:, :, None] * self.obs_dir[:, None, :]
        Ap = np.zeros((self.P, 3, 3))
        bp = np.zeros((self.P, 3))
        np.add.at(Ap, self.obs_pt, A)
        np.add.at(bp, self.obs_pt, np.einsum("oij,oj->oi", A, c[self.obs_cam]))
        return np.linalg.solve(Ap + 1e-12 * np.eye(3)[None], bp[:, :, None])[:, :, 0]

    def cost(self, c: np.ndarray, X: np.ndarray) -> float:
        cfg = self.cfg
        cost = _bearing_terms(X[self.obs_pt] - c[self.obs_cam], self.obs_dir, cfg.robust_threshold)[3].sum()
        if len(self.cam_edges):
            e = self.cam_edges
            cost += cfg.camera_edge_weight * _bearing_terms(c[e[:, 0]] - c[e[:, 1]], self.cam_dirs, cfg.robust_threshold)[3].sum()
        return float(cost)

    def normal_equations(self, c: np.ndarray, X: np.ndarray):
        """``(JtJ per observation, Hpp, gp, Hcc, gc)`` at ``(c, X)``, the robust weights included."""
        cfg, n, P = self.cfg, self.n, self.P
        obs_pt, obs_cam = self.obs_pt, self.obs_cam
        r, J, w, _ = _bearing_terms(X[obs_pt] - c[obs_cam], self.obs_dir, cfg.robust_threshold)
        JtJ = w[:, None, None] * (np.swapaxes(J, 1, 2) @ J)  # w J^T J, the same block for X and c
        Jtr = w[:, None] * (np.swapaxes(J, 1, 2) @ r[:, :, None])[:, :, 0]
        Hpp = np.zeros((P, 3, 3))
        np.add.at(Hpp, obs_pt, JtJ)
        gp = np.zeros((P, 3))
        np.add.at(gp, obs_pt, Jtr)
        Hcc = np.zeros((n, n, 3, 3))
        np.add.at(Hcc, (obs_cam, obs_cam), JtJ)
        gc = np.zeros((n, 3))
        np.add.at(gc, obs_cam, -Jtr)  # d delta / d c = -I
        if len(self.cam_edges):
            re, Je, we, _ = _bearing_terms(c[self.cam_edges[:, 0]] - c[self.cam_edges[:, 1]], self.cam_dirs, cfg.robust_threshold)
            we = we * cfg.camera_edge_weight
            B = we[:, None, None] * np.einsum("eki,ekj->eij", Je, Je)
            ge = we[:, None] * np.einsum("eki,ek->ei", Je, re)
            i, j = self.cam_edges[:, 0], self.cam_edges[:, 1]
            np.add.at(Hcc, (i, i), B)
            np.add.at(Hcc, (j, j), B)
            np.add.at(Hcc, (i, j), -B)
            np.add.at(Hcc, (j, i), -B)
            np.add.at(gc, i, ge)
            np.add.at(gc, j, -ge)
        return JtJ, Hpp, gp, Hcc, gc

    def solve(self, H, lam: float) -> tuple[np.ndarray, np.ndarray]:
        """One damped Gauss-Newton step ``(dc, dX)``: the points eliminated, the reference camera fixed."""
        JtJ, Hpp, gp, Hcc, gc = H
        n, obs_pt, obs_cam, pa, pb = self.n, self.obs_pt, self.obs_cam, self.pa, self.pb
        Hpp_d = Hpp + lam * (np.einsum("pii->pi", Hpp)[:, :, None] * np.eye(3)[None] + 1e-9 * np.eye(3)[None])
        Hinv = np.linalg.inv(Hpp_d)
        # Schur complement: S = Hcc - sum_p Hcp Hpp^-1 Hpc with Hpc = -JtJ per observation
        JH = JtJ @ Hinv[obs_pt]  # (O, 3, 3) per observation: JtJ_o Hpp^-1
        blocks = JH[pa] @ JtJ[pb]
        S = Hcc.copy()
        np.add.at(S, (obs_cam[pa], obs_cam[pb]), -blocks)
        S = S.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
        S += lam * np.diag(np.diag(S)) + 1e-12 * np.eye(3 * n)
        # reduced gradient: gc - sum_p Hcp Hpp^-1 gp, Hcp = -JtJ
        HinvG = np.einsum("pij,pj->pi", Hinv, gp)
        g_red = gc.copy()
        np.add.at(g_red, obs_cam, np.einsum("oij,oj->oi", JtJ, HinvG[obs_pt]))
        keep = np.repeat(self.free, 3)
        dc = np.zeros(3 * n)
        try:
            dc[keep] = np.linalg.solve(S[np.ix_(keep, keep)], -g_red.reshape(-1)[keep])
        except np.linalg.LinAlgError:
            dc[keep] = np.linalg.lstsq(S[np.ix_(keep, keep)], -g_red.reshape(-1)[keep], rcond=None)[0]
        dc = dc.reshape(n, 3)
        # back-substitution: Hpp dX + Hpc dc = -gp, Hpc dc = -sum JtJ dc_i
        rhs = -gp.copy()
        np.add.at(rhs, obs_pt, np.einsum("oij,oj->oi", JtJ, dc[obs_cam]))
        dX = np.einsum("pij,pj->pi", Hinv, rhs)
        return dc, dX


@dataclass
class Positions:
    """Camera centres of one component and the directions that placed them (local camera indices)."""

    centres: np.ndarray  # (n, 3) world centres, an arbitrary similarity gauge
    edges: np.ndarray  # (E, 2) camera pairs whose directions were averaged
    directions: np.ndarray  # (E, 3) unit world directions of c_i - c_j
    inliers: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # global pair -> matches its direction explains
    positioned_with_points: bool = False


def reestimate_directions(
    component: list[int],
    R_abs: np.ndarray,
    matches: dict[tuple[int, int], np.ndarray],
    normalised: list[np.ndarray],
    cameras: list[CameraSpec],
    attach: set[tuple[int, int]],
    two_view_cfg,
    attach_min_inliers: int,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[tuple[int, int]], list[np.ndarray], list[float], dict[tuple[int, int], np.ndarray]]:
    """Every pair's translation direction with the global rotations fixed (2-point RANSAC on all its putative
    matches, :func:`~prago_cli.stages.two_view.translation_given_rotation`): a pair whose 5-point rotation was
    wrong got a wrong t from it, and pairs the 5-point solver could not verify still carry a direction.

    A direction counts with ``two_view_cfg.min_inliers`` inliers (attach-tier pairs: ``attach_min_inliers``).
    ``progress(done, total)``: every 50 pairs.
    Returns (local pairs, unit directions of ``cam_j_from_cam_i``, weights = inlier counts, global pair -> inliers).
    """
    from prago_cli.stages.two_view import DIRECTION_THRESHOLD_FACTOR, pair_seed, translation_given_rotation

    local = {g: k for k, g in enumerate(component)}
    comp = set(component)
    pairs_out, dirs, weights, inliers = [], [], [], {}
    todo = [(p, m) for p, m in sorted(matches.items()) if p[0] in comp and p[1] in comp and len(m) >= two_view_cfg.min_matches]
    for done, ((i, j), m) in enumerate(todo):
        if progress is not None and done % 50 == 0:
            progress(done, len(todo))
        R_ij = R_abs[local[j]] @ R_abs[local[i]].T
        focal = 0.5 * (cameras[i].mean_focal + cameras[j].mean_focal)
        t, inl = translation_given_rotation(normalised[i][m[:, 0]], normalised[j][m[:, 1]], R_ij, focal,
                                            two_view_cfg.threshold_px * DIRECTION_THRESHOLD_FACTOR, seed=pair_seed(seed, i, j, "direction"))
        need = two_view_cfg.min_inliers if (i, j) not in attach else min(two_view_cfg.min_inliers, attach_min_inliers)
        if t is None or inl.sum() < need:
            continue
        pairs_out.append((local[i], local[j]))
        dirs.append(t)
        weights.append(float(inl.sum()))
        inliers[(i, j)] = m[inl]
    if progress is not None:
        progress(len(todo), len(todo))
    return pairs_out, dirs, weights, inliers


def position_cameras(
    component: list[int],
    R_abs: np.ndarray,
    graph_edges: list[tuple[int, int]],
    attach: set[tuple[int, int]],
    pairs: dict[tuple[int, int], PairGeometry],
    matches: dict[tuple[int, int], np.ndarray],
    normalised: list[np.ndarray],
    cameras: list[CameraSpec],
    features: list[ImageFeatures],
    two_view_cfg,
    attach_min_inliers: int,
    bata_cfg: BataConfig = BataConfig(),
    positioning_cfg: PointPositioningConfig = PointPositioningConfig(),
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Positions:
    """Camera centres of one component (global image indices) with its rotations ``R_abs`` (local order) fixed.

    1. :func:`reestimate_directions` for every pair of the component;
    2. a camera that no re-estimated direction reaches keeps its view-graph edges' 5-point directions;
    3. BATA (:func:`average_translations`);
    4. the point-based positioning (:func:`refine_positions_with_points`) on the tracks of the re-estimated
       directions' inliers, where ``positioning_cfg.enabled`` and the component has 3 or more cameras.

    Against ``pycolmap.run_global_positioning`` on the same rotations and tracks (``bench/bench_vs_pycolmap.py``,
    rows "6 positioning", 2026-12-18) GLOMAP's positioner is more accurate in the median (TUM 0.0252 vs
    0.0283 m, fountain 0.0152 vs 0.0162 m; from BATA's centres 0.0250 / 0.0135 m) though prago is better on
    11-13 of the 20 TUM subsets; it is not bit-reproducible (1e-11 between runs) and 3-10x slower on fountain.
    Kept for now: switching changes every output, and belongs with the bundle-adjustment accuracy work,
    measured end to end there.
    """
    n = len(component)
    t_idx, v, t_w, t_inliers = direction_edges(component, R_abs, graph_edges, attach, pairs, matches, normalised, cameras,
                                               two_view_cfg, attach_min_inliers, seed, progress)
    centres = average_translations(n, t_idx, v, t_w, bata_cfg, seed=seed)
    out = Positions(centres=centres, edges=t_idx, directions=v, inliers=t_inliers)
    if positioning_cfg.enabled and n > 2:
        tracks, bearings = point_tracks(component, t_inliers, features, normalised)
        refined = refine_positions_with_points(R_abs, centres, tracks, bearings, t_idx, v, positioning_cfg)
        if refined is not None:
            out.centres, out.positioned_with_points = refined, True
    return out


def direction_edges(
    component: list[int],
    R_abs: np.ndarray,
    graph_edges: list[tuple[int, int]],
    attach: set[tuple[int, int]],
    pairs: dict[tuple[int, int], PairGeometry],
    matches: dict[tuple[int, int], np.ndarray],
    normalised: list[np.ndarray],
    cameras: list[CameraSpec],
    two_view_cfg,
    attach_min_inliers: int,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[tuple[int, int], np.ndarray]]:
    """The edges BATA averages: :func:`reestimate_directions` for every pair, then, for a camera that no
    re-estimated direction reaches, its view-graph edges' 5-point directions. Returns (E, 2) local pairs, (E, 3)
    unit world directions of ``c_i - c_j``, (E,) weights and the re-estimated pairs' inliers (global pairs)."""
    from prago_cli.stages.view_graph import UnionFind

    local = {g: k for k, g in enumerate(component)}
    t_pairs, t_dirs, t_w, t_inliers = reestimate_directions(component, R_abs, matches, normalised, cameras, attach, two_view_cfg,
                                                            attach_min_inliers, seed, progress)
    sets = UnionFind(len(component))
    for a, b in t_pairs:
        sets.union(a, b)
    for e in graph_edges:
        a, b = local[e[0]], local[e[1]]
        if sets.union(a, b):
            t_pairs.append((a, b))
            t_dirs.append(pairs[e].cam2_from_cam1.t)
            t_w.append(float(pairs[e].num_inliers))
    t_idx = np.array(t_pairs, dtype=np.int64).reshape(-1, 2)
    return t_idx, edge_directions(R_abs, t_idx, np.array(t_dirs).reshape(-1, 3)), np.array(t_w), t_inliers


def point_tracks(
    component: list[int], inliers: dict[tuple[int, int], np.ndarray], features: list[ImageFeatures], normalised: list[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """What :func:`refine_positions_with_points` takes: the tracks of the pairs' ``inliers`` as (local camera,
    keypoint) arrays, and per camera of the component its keypoints' unit bearings (camera axes)."""
    from prago_cli.stages.triangulation import build_tracks

    local = {g: k for k, g in enumerate(component)}
    cand_tracks, _ = build_tracks([len(f) for f in features], inliers)
    tracks = [np.stack([[local[int(a)] for a in t[:, 0]], t[:, 1]], 1) for t in cand_tracks]
    bearings = []
    for g in component:
        x = np.c_[normalised[g], np.ones(len(normalised[g]))]
        bearings.append(x / np.linalg.norm(x, axis=1, keepdims=True))
    return tracks, bearings
