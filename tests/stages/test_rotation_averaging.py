"""Tests of prago_cli.stages.rotation_averaging on synthetic view graphs with exact absolute rotations."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.geometry.rotations import random_rotation, so3_exp
from prago_cli.stages.rotation_averaging import (
    RotationAveragingConfig,
    arrange_parts,
    average_rotations,
    irls_rotation_averaging,
    residuals,
    robust_cost,
    spanning_tree_init,
)
from synthetic import align_rotations


def _graph(rng: np.random.Generator, n: int, p: float = 0.5) -> np.ndarray:
    """A ring (so the graph is connected) plus random chords."""
    edges = {(k, k + 1) for k in range(n - 1)} | {(0, n - 1)}
    edges |= {(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < p}
    return np.array(sorted(edges), dtype=np.int64)


def _relative(R: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """``R_ij = R_j R_i^T`` (cam_j_from_cam_i) for cam_from_world rotations."""
    return np.array([R[j] @ R[i].T for i, j in edges])


def _perturb(rng: np.random.Generator, rel: np.ndarray, sigma_deg: float) -> np.ndarray:
    w = rng.normal(size=(len(rel), 3)) * np.deg2rad(sigma_deg) / np.sqrt(3)
    return so3_exp(w) @ rel


@pytest.mark.parametrize("n", [3, 6, 15])
def test_exact_recovery_without_noise(rng, n):
    R = random_rotation(rng, n)
    edges = _graph(rng, n)
    rel = _relative(R, edges)
    out = irls_rotation_averaging(n, edges, rel)
    assert out.shape == (n, 3, 3)
    assert align_rotations(out, R).max() < 1e-5
    # the result is consistent with every edge
    assert np.abs(residuals(out, edges, rel)).max() < 1e-7
    # gauge: some camera is the identity
    assert min(np.abs(out[k] - np.eye(3)).max() for k in range(n)) < 1e-12


def test_exact_recovery_on_a_tree(rng):
    n = 7
    R = random_rotation(rng, n)
    edges = np.array([(0, 1), (1, 2), (1, 3), (3, 4), (0, 5), (6, 5)])  # (6, 5): stored "backwards"
    rel = _relative(R, edges)
    assert align_rotations(spanning_tree_init(n, edges, rel, np.ones(len(edges)), 0), R).max() < 1e-5
    assert align_rotations(average_rotations(n, edges, rel), R).max() < 1e-5


def test_noise_and_outliers_irls_beats_a_spanning_tree():
    rng = np.random.default_rng(2024)
    n = 12
    R = random_rotation(rng, n)
    edges = _graph(rng, n, p=0.45)
    rel = _perturb(rng, _relative(R, edges), 1.0)
    ring = np.array([j == i + 1 for i, j in edges])
    # 15% outlier edges, one of them on the ring (the max-weight spanning tree below)
    n_out = int(round(0.15 * len(edges)))
    out_idx = np.r_[np.flatnonzero(ring)[4], rng.choice(np.flatnonzero(~ring), n_out - 1, replace=False)]
    rel[out_idx] = random_rotation(rng, n_out)
    weights = np.where(ring, 2.0, 1.0)
    tree = spanning_tree_init(n, edges, rel, weights, 0)
    est = irls_rotation_averaging(n, edges, rel, weights)
    err_tree = align_rotations(tree, R).mean()
    err_irls = align_rotations(est, R).mean()
    assert err_irls < 1.5
    assert err_tree > 5 * err_irls and err_tree > 10.0
    # the outliers are the edges with large residuals
    res = np.degrees(np.linalg.norm(residuals(est, edges, rel), axis=1))
    assert np.all(res[out_idx] > 10.0)
    assert np.median(np.delete(res, out_idx)) < 2.0


def test_glomap_method_returns_rotations():
    rng = np.random.default_rng(5)
    n = 8
    R = random_rotation(rng, n)
    edges = _graph(rng, n, p=0.6)
    rel = _perturb(rng, _relative(R, edges), 0.5)
    w = rng.integers(50, 200, len(edges)).astype(float)
    out = average_rotations(n, edges, rel, w, RotationAveragingConfig(method="glomap"))
    assert out.shape == (n, 3, 3)
    np.testing.assert_allclose(np.swapaxes(out, -1, -2) @ out, np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-9)
    assert align_rotations(out, R).mean() < 1.0


def test_low_weight_outlier_edge_is_ignored():
    rng = np.random.default_rng(9)
    n = 4
    R = random_rotation(rng, n)
    edges = np.array([(0, 1), (1, 2), (2, 3), (0, 3)])
    rel = _relative(R, edges)
    rel[0] = so3_exp(np.array([0.0, 0.0, np.deg2rad(30.0)])) @ rel[0]  # edge (0, 1) is 30 degrees off
    good = irls_rotation_averaging(n, edges, rel, np.array([1.0, 100.0, 100.0, 100.0]))
    assert align_rotations(good, R).max() < 0.05
    # the same graph with the low weight on a correct edge: the outlier is believed and the error shows
    bad = irls_rotation_averaging(n, edges, rel, np.array([100.0, 100.0, 1.0, 100.0]))
    assert align_rotations(bad, R).max() > 5.0
    # without support weighting the weights play no part in the refinement from a given start
    cfg = RotationAveragingConfig(weight_by_support=False)
    init = R @ R[0].T  # any start: here the truth in camera 0's gauge
    a = irls_rotation_averaging(n, edges, rel, np.array([1.0, 100.0, 100.0, 100.0]), cfg, init=init)
    b = irls_rotation_averaging(n, edges, rel, np.array([100.0, 100.0, 1.0, 100.0]), cfg, init=init)
    np.testing.assert_allclose(a, b, atol=1e-12)
    # and average_rotations (several spanning-tree starts) believes the well-supported edges too
    assert align_rotations(average_rotations(n, edges, rel, np.array([1.0, 100.0, 100.0, 100.0])), R).max() < 0.05


def test_residuals_and_robust_cost(rng):
    n = 5
    R = random_rotation(rng, n)
    edges = _graph(rng, n)
    rel = _relative(R, edges)
    assert np.abs(residuals(R, edges, rel)).max() < 1e-7
    assert robust_cost(R, edges, rel, np.ones(len(edges))) < 1e-12
    off = rel.copy()
    off[0] = so3_exp(np.array([0.0, np.deg2rad(5.0), 0.0])) @ rel[0]
    r = residuals(R, edges, off)
    assert np.degrees(np.linalg.norm(r[0])) == pytest.approx(5.0, abs=1e-6)
    # Geman-McClure: e^2 / (e^2 + sigma^2) = 1/2 at e = sigma
    assert robust_cost(R, edges, off, np.ones(len(edges)), sigma_deg=5.0) == pytest.approx(0.5, abs=1e-6)


def test_average_rotations_trivial_and_errors(rng):
    out = average_rotations(1, np.zeros((0, 2), np.int64), np.zeros((0, 3, 3)))
    np.testing.assert_allclose(out, np.eye(3)[None])
    R = random_rotation(rng, 2)
    edges = np.array([(0, 1)])
    out = average_rotations(2, edges, _relative(R, edges))
    assert align_rotations(out, R).max() < 1e-5
    with pytest.raises(ValueError):
        average_rotations(2, edges, _relative(R, edges), cfg=RotationAveragingConfig(method="nope"))


def test_arrange_parts_keeps_each_part_and_takes_the_arrangement(rng):
    truth = random_rotation(rng, 7)
    parts = [[0, 1, 2], [3, 4, 5], [6]]
    # inside: exact within each part, each part turned by its own arbitrary world rotation
    inside = truth.copy()
    for part in parts:
        inside[part] = truth[part] @ random_rotation(rng)
    # arrangement: every camera a few degrees off the truth
    arrangement = np.array([R @ so3_exp(np.radians(rng.normal(0, 2.0, 3))) for R in truth])
    out = arrange_parts(inside, arrangement, parts)
    for part in parts:  # relative rotations within a part are exactly the inside ones
        for i in part:
            for j in part:
                assert np.allclose(out[j] @ out[i].T, inside[j] @ inside[i].T, atol=1e-12)
    assert np.allclose(out[6], arrangement[6])
    assert np.allclose(np.einsum("kij,kil->kjl", out, out), np.eye(3), atol=1e-12)
    # and the parts sit where the arrangement puts them: close to the truth (up to one global rotation)
    err = align_rotations(out, truth)
    err_arr = align_rotations(arrangement, truth)
    assert np.max(err) < 6.0 and np.max(err) <= np.max(err_arr) + 1.0
    # one part holding every camera: the inside solution itself, in the arrangement's frame
    whole = arrange_parts(inside[:3], arrangement[:3], [[0, 1, 2]])
    assert np.allclose(whole[1] @ whole[0].T, inside[1] @ inside[0].T, atol=1e-12)


def test_the_averaging_network_starts_in_its_training_gauge(rng):
    """The averaging network reads orientations in the frame it is started in (prago_cli.networks.rago),
    so ``prago run``'s start (``average_rotations``) and training's (``irls_start``) must fix the same
    gauge: the camera of largest support-weighted degree is the identity, with noisy, weighted edges."""
    from prago_cli.geometry.rotations import canonical_quat, matrix_to_quat
    from prago_cli.lab.data import irls_start

    n = 8
    R = random_rotation(rng, n)
    edges = _graph(rng, n, 0.4)
    rel = _perturb(rng, _relative(R, edges), 3.0)
    w = rng.uniform(10, 200, len(edges))
    degree = np.bincount(edges.ravel(), weights=np.r_[w, w], minlength=n)
    ref = int(np.argmax(degree))
    assert ref != int(np.argmax(np.bincount(edges.ravel(), minlength=n)))  # the weights decide here
    run = average_rotations(n, edges, rel, w, RotationAveragingConfig(method="irls"), seed=0)
    pose = np.c_[canonical_quat(matrix_to_quat(rel)), np.zeros((len(rel), 3))]
    train = irls_start(n, edges, pose, w)
    for start in (run, train):
        assert np.abs(start[ref] - np.eye(3)).max() < 1e-9
    assert align_rotations(run, train).max() < 1e-3


def test_large_graphs_score_only_the_finalists():
    """From ``finalists_min_cameras`` cameras, a caller's score judges at most ``finalists`` solutions (the best by
    consensus); below it, every distinct solution."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from bench_averaging_scale import synthetic_graph

    from prago_cli.stages.rotation_averaging import RotationAveragingConfig, average_rotations

    n = 40
    _, _, edges, R_rel, _, w = synthetic_graph(n, 6, 0.3, 1)  # many outliers: the starts end apart
    for min_cams, most in ((n, 2), (n + 1, None)):
        calls = []
        cfg = RotationAveragingConfig(method="irls", finalists_min_cameras=min_cams, finalists=2)
        average_rotations(n, edges, R_rel, w, cfg, score=lambda R: calls.append(1) or float(len(calls)))
        if most is not None:
            assert 1 <= len(calls) <= most
        else:
            assert len(calls) > 2  # every distinct solution scored
