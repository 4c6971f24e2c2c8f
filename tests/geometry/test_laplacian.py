"""The fixed-pattern sparse Laplacian and the sparse averaging paths it serves (large graphs)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from prago_cli.geometry.laplacian import SparseLaplacian


def _dense(n, edges, w, ref, ridge):
    L = np.zeros((n, n))
    for (a, b), x in zip(edges, w):
        L[a, a] += x
        L[b, b] += x
        L[a, b] -= x
        L[b, a] -= x
    keep = np.arange(n) != ref
    return L[np.ix_(keep, keep)] + ridge * np.eye(n - 1)


def test_matrix_and_solve_equal_the_dense_laplacian():
    rng = np.random.default_rng(0)
    n = 40
    edges = np.array(sorted({(min(a, b), max(a, b)) for a, b in rng.integers(0, n, (150, 2)) if a != b} | {(k, k + 1) for k in range(n - 1)}))
    lap = SparseLaplacian(n, edges, ref=5)
    for _ in range(3):  # new weights on the same pattern
        w = rng.uniform(0.1, 2.0, len(edges))
        np.testing.assert_allclose(lap.matrix(w, 1e-3).toarray(), _dense(n, edges, w, 5, 1e-3), atol=1e-12)
        rhs = rng.normal(size=(n, 3))
        x = lap.solve(w, rhs, ridge=1e-9)
        keep = np.arange(n) != 5
        np.testing.assert_allclose(x[keep], np.linalg.solve(_dense(n, edges, w, 5, 1e-9), rhs[keep]), atol=1e-9)
        assert np.all(x[5] == 0)


def test_sparse_averaging_equals_the_dense_one(monkeypatch):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from bench_averaging_scale import synthetic_graph

    import prago_cli.stages.rotation_averaging as ra
    import prago_cli.stages.translation_averaging as ta

    n = 80
    assert n >= ra.SPARSE_MIN_CAMERAS and n >= ta.SPARSE_MIN_CAMERAS
    R, c, edges, R_rel, t_rel, w = synthetic_graph(n, 8, 0.05, 3)
    cfg = ra.RotationAveragingConfig(method="irls", num_hypotheses=2)

    def both():  # the translations of each BATA solver, both from the LUD start (sparse or dense)
        Rs = ra.average_rotations(n, edges, R_rel, w, cfg)
        v = ta.edge_directions(Rs, edges, t_rel)
        return Rs, [ta.average_translations(n, edges, v, w, ta.BataConfig(solver=s)) for s in ("alternation", "lm")]

    R_sparse, c_sparse = both()
    monkeypatch.setattr(ra, "SPARSE_MIN_CAMERAS", 10**9)
    monkeypatch.setattr(ta, "SPARSE_MIN_CAMERAS", 10**9)
    R_dense, c_dense = both()
    assert np.abs(R_sparse - R_dense).max() < 1e-9
    for a, b in zip(c_sparse, c_dense):
        assert np.abs(a - b).max() < 1e-6


def test_block_laplacian_equals_the_dense_sum():
    from prago_cli.geometry.laplacian import block_laplacian

    rng = np.random.default_rng(1)
    n = 7
    edges = np.array([(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (0, 6), (1, 4)])
    G = rng.normal(size=(len(edges), 3, 3))
    B = np.einsum("eki,ekj->eij", G, G)
    dense = np.zeros((3 * n, 3 * n))
    for (a, b), blk in zip(edges, B):
        for p, q, sgn in ((a, a, 1), (b, b, 1), (a, b, -1), (b, a, -1)):
            dense[3 * p:3 * p + 3, 3 * q:3 * q + 3] += sgn * blk
    np.testing.assert_allclose(block_laplacian(n, edges, B).toarray(), dense, atol=1e-12)
    # x^T L x = sum_e |G_e (x_i - x_j)|^2
    x = rng.normal(size=(n, 3))
    D = x[edges[:, 0]] - x[edges[:, 1]]
    assert np.isclose(x.ravel() @ block_laplacian(n, edges, B) @ x.ravel(), np.sum(np.einsum("eij,ej->ei", G, D) ** 2))
