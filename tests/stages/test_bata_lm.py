"""BATA's Levenberg-Marquardt solver (large graphs): exact on exact directions, stationary, better than the capped
alternation where that one has not converged."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from prago_cli.stages import translation_averaging as ta


def _graph(n, seed, noise_deg=0.0, outliers=0.0):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from bench_averaging_scale import synthetic_graph

    R, c, edges, _, _, w = synthetic_graph(n, 8, 0.0, seed)
    rng = np.random.default_rng(seed)
    v = c[edges[:, 0]] - c[edges[:, 1]]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v += rng.normal(0, np.deg2rad(noise_deg) / np.sqrt(3), v.shape)
    bad = rng.random(len(v)) < outliers
    v[bad] = rng.normal(size=(int(bad.sum()), 3))
    return c, edges, v / np.linalg.norm(v, axis=1, keepdims=True), w


def _aligned_error(c_true, c):
    """Mean centre error after the best similarity, as a share of the extent."""
    a, b = c_true - c_true.mean(0), c - c.mean(0)
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    Rot = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (b**2).sum()
    return float(np.linalg.norm(s * b @ Rot - a, axis=1).mean() / np.linalg.norm(a, axis=1).max())


def test_lm_recovers_exact_centres():
    c_true, edges, v, w = _graph(120, 0)
    c = ta.average_translations(len(c_true), edges, v, w, ta.BataConfig(solver="lm"))
    assert _aligned_error(c_true, c) < 1e-6
    assert ta.bata_residuals(c, edges, v).max() < 1e-6


def test_lm_ends_at_a_stationary_point_and_beats_the_capped_alternation():
    c_true, edges, v, w = _graph(300, 1, noise_deg=1.0, outliers=0.05)
    n = len(c_true)
    c = ta.average_translations(n, edges, v, w, ta.BataConfig(solver="lm"))
    # the robust cost's gradient in the centres (scales at their optimum) is ~0 against its size at the start
    def grad(x):
        D = x[edges[:, 0]] - x[edges[:, 1]]
        dot = (D * v).sum(1)
        d = np.where(dot > 0, dot / (D**2).sum(1), 0.0)
        res = d[:, None] * D - v
        wr = ta._huber(np.linalg.norm(res, axis=1), 0.1)[1]
        g = np.zeros_like(x)
        np.add.at(g, edges[:, 0], (wr * d)[:, None] * res)
        np.add.at(g, edges[:, 1], -(wr * d)[:, None] * res)
        return np.linalg.norm(g) * np.mean(np.linalg.norm(D, axis=1))  # scale-free

    start = ta._lud_init_sparse(n, edges, v, 10)
    assert grad(c) < 1e-4 * grad(start)
    alt = ta.average_translations(n, edges, v, w, ta.BataConfig(solver="alternation"))
    assert _aligned_error(c_true, c) < _aligned_error(c_true, alt)


def test_solver_auto_keeps_the_alternation_on_small_graphs():
    c_true, edges, v, w = _graph(20, 2, noise_deg=1.0)
    auto = ta.average_translations(20, edges, v, w, ta.BataConfig())
    alt = ta.average_translations(20, edges, v, w, ta.BataConfig(solver="alternation"))
    np.testing.assert_array_equal(auto, alt)
