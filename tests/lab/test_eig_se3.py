"""EIG-SE3 spectral synchronisation: exact on noise-free graphs, close under noise, conventions."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.lab.eig_se3 import eig_rotations, eig_se3
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import angle_between, random_rotation, so3_exp


def _graph(rng, n=8, p=0.6):
    R = random_rotation(rng, n)
    c = rng.uniform(-2, 2, (n, 3))
    cams = [Rigid3(R[k], -R[k] @ c[k]) for k in range(n)]  # cam_from_world
    edges = [(i, i + 1) for i in range(n - 1)] + [(i, j) for i in range(n) for j in range(i + 2, n) if rng.random() < p]
    rel = [cams[j] * cams[i].inverse() for i, j in edges]  # cam_j_from_cam_i
    return cams, np.array(edges), rel


def _rot_errors(est, cams):
    """Errors after fixing the gauge by camera 0."""
    G = est[0].T @ cams[0].R
    return np.degrees([float(angle_between(est[k] @ G, cams[k].R)) for k in range(len(cams))])


def test_rotations_exact_without_noise(rng):
    cams, edges, rel = _graph(rng)
    R = eig_rotations(len(cams), edges, np.array([r.R for r in rel]))
    assert np.allclose(R[0], np.eye(3), atol=1e-9)  # gauge: the reference camera is the identity
    assert _rot_errors(R, cams).max() < 1e-3
    for (i, j), r in zip(edges, rel):  # the model: R_ij = R_j R_i^T
        assert np.allclose(R[j] @ R[i].T, r.R, atol=1e-6)


def test_rotations_with_noise_and_weights(rng):
    cams, edges, rel = _graph(rng, n=10)
    noisy = np.array([so3_exp(rng.normal(0, np.deg2rad(1.0), 3)) @ r.R for r in rel])
    R = eig_rotations(len(cams), edges, noisy)
    assert np.median(_rot_errors(R, cams)) < 2.0
    # one twisted pair (180 degrees) pulls the non-robust solution; a zero weight removes it
    bad = noisy.copy()
    bad[3] = so3_exp(np.array([np.pi, 0.0, 0.0])) @ bad[3]
    w = np.ones(len(edges))
    w[3] = 0.0
    assert np.median(_rot_errors(eig_rotations(len(cams), edges, bad, weights=w), cams)) < 2.0


def test_se3_exact_with_metric_translations(rng):
    cams, edges, rel = _graph(rng)
    est = eig_se3(len(cams), edges, rel)
    for i in range(len(cams)):
        for j in range(len(cams)):
            a = (est[j] * est[i].inverse()).matrix()
            b = (cams[j] * cams[i].inverse()).matrix()
            assert np.allclose(a, b, atol=1e-8)
    assert np.allclose(est[0].matrix(), np.eye(4), atol=1e-9)


def test_se3_rescales_unit_translations(rng):
    cams, edges, rel = _graph(rng)
    unit = [Rigid3(r.R, r.t / np.linalg.norm(r.t)) for r in rel]
    norms = np.array([np.linalg.norm(r.t) for r in rel])
    est = eig_se3(len(cams), edges, unit, translation_norms=norms)
    c_est = np.array([p.centre() for p in est])
    c_gt = np.array([c.centre() for c in cams])
    # same gauge as camera 0: compare camera-0-relative centres
    G = cams[0]
    c_gt0 = np.array([G.apply(c) for c in c_gt])
    assert np.allclose(c_est, c_gt0, atol=1e-6)


def test_bad_edges_raise():
    with pytest.raises(ValueError):
        eig_rotations(3, np.array([[0, 3]]), np.eye(3)[None])
    with pytest.raises(ValueError):
        eig_rotations(3, np.array([[1, 1]]), np.eye(3)[None])
