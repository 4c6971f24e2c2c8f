"""Stage 5: rotation averaging (classical paths).

``irls``: robust averaging after Chatterjee & Govindu, as GLOMAP does it: a maximum spanning tree
(weighted by edge support) gives the start, a few L1 steps then iteratively reweighted least squares
with the Geman-McClure weight ``sigma^2 / (e^2 + sigma^2)^2`` refine it. Each step linearises
``R_j^T R_ij R_i = exp(omega_ij)`` around the current ``cam_from_world`` rotations; the update
``R_i <- R_i exp(delta_i)`` (world-side perturbation) gives ``delta_j - delta_i = omega_ij``, so the
normal equations are a weighted graph Laplacian, the same for each of the three axes, with one
reference camera held fixed for the gauge. Edge weights multiply the robust weights (the inlier
count by default: well-supported edges are the accurate ones).

``glomap``: COLMAP's GLOMAP averager through ``pycolmap.run_rotation_averaging``.

Entry point: :func:`average_rotations`. Edges are ``(i, j)`` with the rotation of ``cam_j_from_cam_i``
(``R_ij = R_j R_i^T`` for ``cam_from_world`` rotations ``R_i``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree, breadth_first_order

from prago_cli.geometry.rotations import so3_exp, so3_log
from prago_cli.stages.view_graph import UnionFind
from prago_cli.types import StrChoice


class RotationMethod(StrChoice):
    AUTO = "auto"  # prago whenever the weights load, else irls
    PRAGO = "prago"  # the averaging network, started from irls
    IRLS = "irls"
    GLOMAP = "glomap"


class RotationEdges(StrChoice):
    CANDIDATES = "candidates"  # every verified pair of the component
    GRAPH = "graph"  # view-graph edges only


# Each L1 step solves least absolute deviations by this many reweighted least-squares solves, with residuals
# floored at L1_RESIDUAL_FLOOR_RAD (about 0.006 degrees) so that an edge already fitted does not get an infinite weight.
L1_INNER_ITERS = 20
L1_RESIDUAL_FLOOR_RAD = 1e-4
# GLOMAP's averager reads only the rotations of its pose graph; the reconstruction it writes into needs a
# camera, and any one does (its intrinsics are never used): a 640 x 480 SIMPLE_PINHOLE with a 500 px focal
GLOMAP_PLACEHOLDER_CAMERA = ("SIMPLE_PINHOLE", 500.0, 640, 480)


@dataclass(frozen=True)
class RotationAveragingConfig:
    method: RotationMethod = RotationMethod.AUTO  # auto: prago whenever the weights load, else irls | prago | irls | glomap
    l1_iters: int = 5  # outer L1 steps (each solved by reweighting)
    irls_iters: int = 100  # Geman-McClure IRLS steps
    sigma_deg: float = 5.0  # Geman-McClure scale
    weight_by_support: bool = True  # multiply robust weights by the edge weights (inlier counts)
    tol_rad: float = 1e-7  # stop when the largest update is below this
    num_hypotheses: int = 32  # spanning trees tried as starts (1: the maximum spanning tree only)
    edges: RotationEdges = RotationEdges.CANDIDATES  # "candidates": every verified pair of the component | "graph": view-graph edges only
    # graphs of this many cameras or more (above the 5-30 images of every recorded result) give a caller's score only
    # the ``finalists`` best of their distinct solutions by consensus: the score costs seconds each on large graphs
    finalists_min_cameras: int = 31
    finalists: int = 4


# Graphs of at least this many cameras solve their normal equations as sparse matrices (SuperLU); smaller ones
# densely, as every recorded result on 5-30 images was computed (the same math: results agree to round-off).
SPARSE_MIN_CAMERAS = 64


def _laplacian_solve(n: int, edges: np.ndarray, w: np.ndarray, rhs_edge: np.ndarray, ref: int) -> np.ndarray:
    """Solve ``min sum_e w_e |x_j - x_i - r_e|^2`` with ``x_ref = 0``; edges (E, 2), r (E, 3) -> x (n, 3)."""
    i, j = edges[:, 0], edges[:, 1]
    L = np.zeros((n, n))
    np.add.at(L, (i, i), w)
    np.add.at(L, (j, j), w)
    np.add.at(L, (i, j), -w)
    np.add.at(L, (j, i), -w)
    b = np.zeros((n, 3))
    np.add.at(b, j, w[:, None] * rhs_edge)
    np.add.at(b, i, -w[:, None] * rhs_edge)
    keep = np.arange(n) != ref
    x = np.zeros((n, 3))
    Lr = L[np.ix_(keep, keep)] + 1e-12 * np.eye(n - 1)
    x[keep] = np.linalg.solve(Lr, b[keep])
    return x


def _laplacian_solver(n: int, edges: np.ndarray, ref: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``solve(w, r)`` of :func:`_laplacian_solve` for one graph: dense under ``SPARSE_MIN_CAMERAS`` cameras, else a
    sparse Laplacian whose pattern is built once (:class:`~prago_cli.geometry.laplacian.SparseLaplacian`)."""
    if n < SPARSE_MIN_CAMERAS:
        return lambda w, rhs_edge: _laplacian_solve(n, edges, w, rhs_edge, ref)
    from prago_cli.geometry.laplacian import SparseLaplacian

    lap = SparseLaplacian(n, edges, ref)
    i, j = edges[:, 0], edges[:, 1]

    def solve(w: np.ndarray, rhs_edge: np.ndarray) -> np.ndarray:
        b = np.zeros((n, 3))
        np.add.at(b, j, w[:, None] * rhs_edge)
        np.add.at(b, i, -w[:, None] * rhs_edge)
        return lap.solve(w, b, ridge=1e-12)

    return solve


def spanning_tree_init(n: int, edges: np.ndarray, rel: np.ndarray, weights: np.ndarray, root: int) -> np.ndarray:
    """Chain relative rotations along the maximum-weight spanning tree from ``root`` (R_root = I)."""
    # minimum spanning tree of (max - w + 1) is a maximum spanning tree of w (all entries stay > 0)
    cost = weights.max() - weights + 1.0
    if n >= SPARSE_MIN_CAMERAS:
        tree = _sparse_tree(n, edges, cost)
    else:
        W = np.zeros((n, n))
        for (a, b), c in zip(edges, cost):
            if W[a, b] == 0 or c < W[a, b]:
                W[a, b] = W[b, a] = c
        tree = minimum_spanning_tree(W).toarray()
        tree = np.maximum(tree, tree.T) > 0
    order, pred = breadth_first_order(tree, root, directed=False, return_predecessors=True)
    lookup = {(int(a), int(b)): k for k, (a, b) in enumerate(edges)}
    R = np.tile(np.eye(3), (n, 1, 1))
    for v in order[1:]:
        u = int(pred[v])
        if (u, int(v)) in lookup:  # R_v = R_uv R_u
            R[v] = rel[lookup[(u, int(v))]] @ R[u]
        else:  # edge stored as (v, u): R_u = R_vu R_v
            R[v] = rel[lookup[(int(v), u)]].T @ R[u]
    return R


def _sparse_tree(n: int, edges: np.ndarray, cost: np.ndarray):
    """The minimum spanning tree of ``edges`` with ``cost`` (the cheapest of duplicated pairs), as a sparse
    symmetric matrix: linear in the edges where the dense form costs n^2."""
    from scipy.sparse import coo_matrix

    a, b = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
    order = np.lexsort((cost, b, a))
    a, b, c = a[order], b[order], cost[order]
    first = np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1])]  # the cheapest copy of each pair
    W = coo_matrix((c[first], (a[first], b[first])), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(W)
    return (tree + tree.T).tocsr()


def residuals(R: np.ndarray, edges: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """(E, 3) tangent residuals ``log(R_j^T R_ij R_i)``."""
    i, j = edges[:, 0], edges[:, 1]
    return so3_log(np.swapaxes(R[j], -1, -2) @ rel @ R[i])


def robust_cost(R: np.ndarray, edges: np.ndarray, rel: np.ndarray, weights: np.ndarray, sigma_deg: float = 5.0) -> float:
    """Weighted Geman-McClure cost of a solution (used to compare starts)."""
    e2 = (residuals(R, edges, rel) ** 2).sum(1)
    s2 = np.deg2rad(sigma_deg) ** 2
    return float(np.sum(weights * e2 / (e2 + s2)))


def irls_rotation_averaging(
    n: int,
    edges: np.ndarray,
    rel: np.ndarray,
    weights: np.ndarray | None = None,
    cfg: RotationAveragingConfig = RotationAveragingConfig(),
    init: np.ndarray | None = None,
) -> np.ndarray:
    """Robust L1 + IRLS averaging on a connected graph; returns (n, 3, 3) ``cam_from_world`` rotations."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    rel = np.asarray(rel, dtype=np.float64).reshape(-1, 3, 3)
    w_edge = np.ones(len(edges)) if weights is None or not cfg.weight_by_support else np.asarray(weights, float)
    w_edge = w_edge / w_edge.mean()
    degree = np.bincount(edges.ravel(), weights=np.r_[w_edge, w_edge], minlength=n)
    ref = int(np.argmax(degree))
    if init is None:
        w_tree = np.ones(len(edges)) if weights is None else np.asarray(weights, float)
        R = spanning_tree_init(n, edges, rel, w_tree, ref)
    else:
        R = np.array(init, dtype=np.float64)
    solve = _laplacian_solver(n, edges, ref)
    # L1: each outer step reweights the linearised problem towards least absolute deviations
    for _ in range(cfg.l1_iters):
        omega = residuals(R, edges, rel)
        delta = np.zeros((n, 3))
        for _ in range(L1_INNER_ITERS):
            r = np.linalg.norm(omega - (delta[edges[:, 1]] - delta[edges[:, 0]]), axis=1)
            delta = solve(w_edge / np.maximum(r, L1_RESIDUAL_FLOOR_RAD), omega)
        R = R @ so3_exp(delta)
        if np.abs(delta).max() < cfg.tol_rad:
            break
    s2 = np.deg2rad(cfg.sigma_deg) ** 2
    for _ in range(cfg.irls_iters):
        omega = residuals(R, edges, rel)
        e2 = (omega**2).sum(1)
        w = w_edge * s2 / (e2 + s2) ** 2 * s2  # Geman-McClure weight, scaled to 1 at e = 0
        delta = solve(w, omega)
        R = R @ so3_exp(delta)
        if np.abs(delta).max() < cfg.tol_rad:
            break
    return R


def glomap_rotation_averaging(
    n: int, edges: np.ndarray, rel: np.ndarray, weights: np.ndarray | None = None, seed: int = 0
) -> np.ndarray | None:
    """GLOMAP's rotation averager (``pycolmap.run_rotation_averaging``); None if it fails."""
    import pycolmap

    from prago_cli.io.conventions import rigid_from_pycolmap

    rec = pycolmap.Reconstruction()
    model, focal, width, height = GLOMAP_PLACEHOLDER_CAMERA
    cam = pycolmap.Camera.create_from_model_name(1, model, focal, width, height)
    rec.add_camera_with_trivial_rig(cam)
    for k in range(n):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{k}", camera_id=1, image_id=k + 1), pycolmap.Rigid3d())
    for k in range(n):
        rec.deregister_frame(rec.image(k + 1).frame_id)
    pg = pycolmap.PoseGraph()
    for e, (a, b) in enumerate(edges):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(rel[e], float)), np.zeros(3)))
        if weights is not None:
            edge.num_matches = int(max(1, round(float(weights[e]))))
        pg.add_edge(int(a) + 1, int(b) + 1, edge)
    pycolmap.set_random_seed(int(seed))
    ok = pycolmap.run_rotation_averaging(pycolmap.RotationEstimatorOptions(), pg, rec, [])
    if not ok:
        return None
    R = np.tile(np.eye(3), (n, 1, 1))
    for k in range(n):
        img = rec.image(k + 1)
        if not img.has_pose:
            return None
        R[k] = rigid_from_pycolmap(img.cam_from_world()).R
    return R


def spanning_tree_hypotheses(
    n: int, edges: np.ndarray, weights: np.ndarray, num: int, seed: int = 0
) -> list[np.ndarray]:
    """Distinct spanning trees (as arrays of edge indices): the maximum-weight tree first, then trees of
    randomly perturbed weights (log-normal, deterministic under ``seed``)."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    seen: set[tuple[int, ...]] = set()
    for k in range(max(1, num)):
        w = weights if k == 0 else weights * np.exp(rng.normal(0.0, 1.0, len(weights)))
        sets = UnionFind(n)
        tree = [int(e) for e in np.argsort(-w, kind="stable") if sets.union(int(edges[e, 0]), int(edges[e, 1]))]
        key = tuple(sorted(tree))
        if key not in seen:
            seen.add(key)
            out.append(np.array(key, dtype=np.int64))
    return out


def arrange_parts(R_inside: np.ndarray, R_arrangement: np.ndarray, parts: list[list[int]]) -> np.ndarray:
    """Each part's relative rotations from ``R_inside``, the parts placed as ``R_arrangement`` places them.

    For part ``P`` the world-side rotation ``G_P = argmin_G sum_{k in P} |R_inside_k G - R_arrangement_k|_F``
    (the projection of ``sum_k R_inside_k^T R_arrangement_k`` onto SO(3)) carries ``R_inside`` onto
    ``R_arrangement`` as a whole; the result is ``R_inside_k G_P``, so ``R_j R_i^T`` within a part is
    exactly ``R_inside``'s. A one-camera part takes ``R_arrangement``'s rotation.

    Args:
        R_inside, R_arrangement: (n, 3, 3) ``cam_from_world`` rotations of the same cameras.
        parts: disjoint lists of camera indices; cameras in no part keep ``R_arrangement``'s rotation.

    Returns:
        (n, 3, 3) rotations.
    """
    from prago_cli.geometry.rotations import project_to_so3

    out = np.array(R_arrangement, dtype=np.float64)
    for part in parts:
        k = np.asarray(part, dtype=np.int64)
        G = project_to_so3(np.einsum("kba,kbc->ac", R_inside[k], R_arrangement[k])[None])[0]
        out[k] = R_inside[k] @ G
    return out


def consensus_score(R: np.ndarray, edges: np.ndarray, rel: np.ndarray, weights: np.ndarray, thr_deg: float = 5.0) -> float:
    """Support of a solution: sum of sqrt(weight) over the edges it explains within ``thr_deg``."""
    ok = np.linalg.norm(residuals(R, edges, rel), axis=1) < np.deg2rad(thr_deg)
    return float(np.sum(np.sqrt(weights) * ok))


def average_rotations(
    n: int,
    edges: np.ndarray,
    rel: np.ndarray,
    weights: np.ndarray | None = None,
    cfg: RotationAveragingConfig = RotationAveragingConfig(),
    seed: int = 0,
    score: Callable[[np.ndarray], float] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """Average relative rotations on a connected graph of ``n`` cameras.

    With ``cfg.num_hypotheses > 1`` (irls), several spanning trees start the robust averaging and the
    solution with the best ``score`` wins (default :func:`consensus_score`; the pipeline scores by how
    many putative matches of *every* pair the rotations explain, which picks the right one of two
    weak bridges where inlier counts cannot).

    Args:
        edges: (E, 2) camera indices ``(i, j)``.
        rel: (E, 3, 3) rotations of ``cam_j_from_cam_i``.
        weights: (E,) edge support (inlier counts); None for uniform.
        score: optional callable ``(n, 3, 3) cam_from_world rotations -> float`` (higher is better).
        progress: optional ``progress(done, total)`` after each start.

    Returns:
        (n, 3, 3) ``cam_from_world`` rotations, gauge fixed by the best-connected camera.

    Kept by hand (``bench/bench_vs_pycolmap.py``, rows "5 rotation averaging", 2026-12-18): GLOMAP's averager
    with its defaults is worse on both dev sets (TUM median 0.857 vs 0.667 deg, fountain 0.147 vs 0.044 deg);
    with inlier-count weights it ties the medians (0.662 / 0.044) but is worse on the hard TUM subsets (by
    3.5-11.7 deg on g008, g010, g016). GLOMAP's solver started from this path's spanning-tree starts
    (``skip_initialization``) was tried as a candidate start and gave 0.857 / 0.147 deg: not added.
    """
    if n == 1:
        return np.eye(3)[None]
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    rel = np.asarray(rel, dtype=np.float64).reshape(-1, 3, 3)
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    if cfg.method == "glomap":
        R = glomap_rotation_averaging(n, edges, rel, w, seed)
        if R is not None:
            return R
        # GLOMAP can refuse tiny graphs; the robust IRLS path always answers
    elif cfg.method not in ("irls", "auto", "prago"):
        raise ValueError(f"unknown rotation averaging method {cfg.method!r} (irls | glomap; prago runs on top of irls)")
    _, starts = spanning_tree_starts(n, edges, rel, w, cfg, cfg.num_hypotheses, seed, progress)
    solutions = distinct_solutions(starts)
    if len(solutions) == 1:
        return solutions[0]
    if score is not None and n >= cfg.finalists_min_cameras and len(solutions) > cfg.finalists:
        # a large graph's starts end in many distinct solutions, and ``score`` (every pair's matches) costs
        # seconds each: the best by the edges' consensus (milliseconds) go on to it
        cons = np.array([consensus_score(R, edges, rel, w) for R in solutions])
        keep = np.sort(np.argsort(-cons, kind="stable")[: max(1, cfg.finalists)])
        solutions = [solutions[k] for k in keep]
    scorer = score if score is not None else (lambda R: consensus_score(R, edges, rel, w))
    scores = [scorer(R) for R in solutions]
    return solutions[int(np.argmax(scores))]


def spanning_tree_starts(
    n: int, edges: np.ndarray, rel: np.ndarray, w: np.ndarray, cfg: RotationAveragingConfig, num: int, seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The robust averaging started from each of ``num`` spanning trees (:func:`spanning_tree_hypotheses`):
    ``(trees, solutions)``, one (n, 3, 3) solution per distinct tree, in the trees' order. ``w`` (E,) the edge
    weights. The gauge is fixed by the best-connected camera; ``progress(done, total)`` after each start."""
    trees = spanning_tree_hypotheses(n, edges, w, num, seed)
    w_norm = w / w.mean()
    degree = np.bincount(edges.ravel(), weights=np.r_[w_norm, w_norm], minlength=n)
    ref = int(np.argmax(degree))
    no_l1 = dataclasses.replace(cfg, l1_iters=0)
    solutions: list[np.ndarray] = []
    for k, tree in enumerate(trees):
        init = spanning_tree_init(n, edges[tree], rel[tree], w[tree], ref)
        # L1 steps pull every start towards the same (weighted-median) basin: only the maximum
        # spanning tree gets them, the other starts keep their own basin for the score to judge
        solutions.append(irls_rotation_averaging(n, edges, rel, w, cfg if k == 0 else no_l1, init=init))
        if progress is not None:
            progress(k + 1, len(trees))
    return trees, solutions


def distinct_solutions(solutions: list[np.ndarray]) -> list[np.ndarray]:
    """The solutions that differ from every earlier one (:func:`same_solution`), in order."""
    out: list[np.ndarray] = []
    for R in solutions:
        if not any(same_solution(R, S) for S in out):
            out.append(R)
    return out


def same_solution(A: np.ndarray, B: np.ndarray, tol_deg: float = 0.5) -> bool:
    """True when two solutions agree up to the gauge (relative rotations within ``tol_deg``)."""
    G = np.swapaxes(A, -1, -2) @ B  # R_i^A^T R_i^B: equal for all i when B = A G
    d = so3_log(np.swapaxes(G[0], -1, -2)[None] @ G)
    return bool(np.all(np.linalg.norm(d, axis=1) < np.deg2rad(tol_deg)))


def matches_explained_score(
    component: list[int],
    matches: dict[tuple[int, int], np.ndarray],
    normalised: list[np.ndarray],
    cameras: list,
    two_view_cfg,
    seed: int,
) -> Callable[[np.ndarray], float]:
    """Score of candidate rotations of one component: the putative matches of all its pairs (with at least
    ``two_view_cfg.min_matches``) that some translation explains once the relative rotation is fixed
    (:func:`~prago_cli.stages.two_view.pair_matches_explained`).

    Returns ``score(R_abs)`` for (n, 3, 3) ``cam_from_world`` rotations indexed as ``component``; it remembers
    what it scored (the averager scores its solutions, and the winner is scored again against the network's).
    """
    from prago_cli.stages.two_view import pair_matches_explained, pair_seed

    local = {g: k for k, g in enumerate(component)}
    comp = set(component)
    todo = [(p, m) for p, m in sorted(matches.items()) if p[0] in comp and p[1] in comp and len(m) >= two_view_cfg.min_matches]
    seen: dict[bytes, float] = {}

    def one(i: int, j: int, m: np.ndarray, R_abs: np.ndarray) -> int:
        focal = 0.5 * (cameras[i].mean_focal + cameras[j].mean_focal)
        R_ij = R_abs[local[j]] @ R_abs[local[i]].T
        return pair_matches_explained(normalised[i][m[:, 0]], normalised[j][m[:, 1]], R_ij, focal, two_view_cfg, pair_seed(seed, i, j, "direction"))

    def score(R_abs: np.ndarray) -> float:
        key = np.ascontiguousarray(R_abs, dtype=np.float64).tobytes()
        if key not in seen:
            seen[key] = float(sum(one(i, j, m, R_abs) for (i, j), m in todo))
        return seen[key]

    return score
