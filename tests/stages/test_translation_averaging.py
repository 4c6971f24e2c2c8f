"""Tests of prago_cli.stages.translation_averaging (BATA and point-based positioning) on exact synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.evaluation import umeyama_sim3
from prago_cli.stages.translation_averaging import (
    PointPositioningConfig,
    average_translations,
    bata_residuals,
    edge_directions,
    refine_positions_with_points,
    weakly_constrained,
)
from prago_cli.stages.two_view import normalise_keypoints
from synthetic import make_features, make_scene


def _sim3_errors(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    s, R, t = umeyama_sim3(est, gt)
    return np.linalg.norm(s * est @ R.T + t - gt, axis=1)


def _ring_with_chords(n: int, step: int = 2) -> np.ndarray:
    """2-edge-connected: a ring plus chords (k, k + step)."""
    edges = {tuple(sorted((k, (k + 1) % n))) for k in range(n)}
    edges |= {tuple(sorted((k, (k + step) % n))) for k in range(n)}
    return np.array(sorted(edges), dtype=np.int64)


@pytest.fixture(scope="module")
def scene():
    return make_scene(np.random.default_rng(31), n_cams=8, n_points=240)


def _directions(scene, edges: np.ndarray) -> np.ndarray:
    t_rel = np.array([scene.relative(i, j).t for i, j in edges])
    return edge_directions(scene.rotations, edges, t_rel)


# ----------------------------------------------------------------------------------- directions


def test_edge_directions_sign_convention(scene):
    edges = np.array([(0, 1), (2, 5), (7, 3)])
    C = scene.centres
    rng = np.random.default_rng(0)
    # cam_j_from_cam_i translations, arbitrarily scaled (two-view translations are unit or unknown scale)
    t_rel = np.array([scene.relative(i, j).t * rng.uniform(0.1, 10.0) for i, j in edges])
    v = edge_directions(scene.rotations, edges, t_rel)
    for (i, j), vij in zip(edges, v):
        d = C[i] - C[j]
        np.testing.assert_allclose(vij, d / np.linalg.norm(d), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)


def test_bata_residuals_are_sines(scene):
    C = scene.centres
    edges = np.array([(0, 1)])
    d = (C[0] - C[1]) / np.linalg.norm(C[0] - C[1])
    assert bata_residuals(C, edges, d[None])[0] == pytest.approx(0.0, abs=1e-12)
    assert bata_residuals(C, edges, -d[None])[0] == pytest.approx(1.0)  # opposite direction: d_ij = 0
    perp = np.cross(d, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    for ang in [10.0, 30.0, 60.0]:
        a = np.deg2rad(ang)
        v = np.cos(a) * d + np.sin(a) * perp
        assert bata_residuals(C, edges, v[None])[0] == pytest.approx(np.sin(a), abs=1e-12)


# ----------------------------------------------------------------------------------- BATA


@pytest.mark.parametrize("step", [2, 3])
def test_bata_exact_on_noise_free_graph(scene, step):
    edges = _ring_with_chords(scene.n_cams, step)
    c = average_translations(scene.n_cams, edges, _directions(scene, edges))
    assert c.shape == (scene.n_cams, 3)
    assert _sim3_errors(c, scene.centres).max() < 1e-6 * scene.size
    # gauge: centroid at the origin, mean edge length 1
    np.testing.assert_allclose(c.mean(0), 0.0, atol=1e-9)
    assert np.mean(np.linalg.norm(c[edges[:, 0]] - c[edges[:, 1]], axis=1)) == pytest.approx(1.0)
    # not mirrored: the directions themselves are reproduced (positive scale)
    d = c[edges[:, 0]] - c[edges[:, 1]]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(d, _directions(scene, edges), atol=1e-6)


@pytest.mark.parametrize("graph,flip", [("complete", 5), ("ring", 0), ("ring", 7), ("ring", 12)])
def test_bata_robust_to_one_flipped_direction(scene, graph, flip):
    n = scene.n_cams
    if graph == "complete":
        edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    else:
        edges = _ring_with_chords(n, 2)  # every camera has degree 4
    v = _directions(scene, edges)
    v[flip] = -v[flip]
    c = average_translations(n, edges, v)
    assert _sim3_errors(c, scene.centres).max() < 0.01 * scene.size
    r = bata_residuals(c, edges, v)
    assert r[flip] > 0.9 and np.median(np.delete(r, flip)) < 1e-3


def test_bata_with_noise_is_close(scene):
    rng = np.random.default_rng(3)
    n = scene.n_cams
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    v = _directions(scene, edges) + rng.normal(scale=np.deg2rad(1.0), size=(len(edges), 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    c = average_translations(n, edges, v)
    assert _sim3_errors(c, scene.centres).mean() < 0.02 * scene.size


def test_bata_two_and_one_cameras(scene):
    edges = np.array([(0, 1)])
    v = _directions(scene, edges)
    c = average_translations(2, edges, v)
    np.testing.assert_allclose((c[0] - c[1]) / np.linalg.norm(c[0] - c[1]), v[0], atol=1e-12)
    np.testing.assert_allclose(average_translations(1, np.zeros((0, 2)), np.zeros((0, 3))), np.zeros((1, 3)))


def test_weakly_constrained_finds_degree_one_cameras():
    edges = np.array([(0, 1), (1, 2), (0, 2), (2, 3), (1, 4)])
    assert weakly_constrained(6, edges) == [3, 4, 5]  # 5 has no edge at all
    assert weakly_constrained(3, np.array([(0, 1), (1, 2), (0, 2)])) == []


# ----------------------------------------------------------------------------------- point-based positioning


def _tracks_and_bearings(scene, sf):
    n = scene.n_cams
    lookup = [{int(p): k for k, p in enumerate(ids) if p >= 0} for ids in sf.point_ids]
    tracks = []
    for p in range(len(scene.points)):
        t = [(k, lookup[k][p]) for k in range(n) if p in lookup[k]]
        if len(t) >= 2:
            tracks.append(np.array(t, dtype=np.int64))
    bearings = []
    for f in sf.features:
        x = np.c_[normalise_keypoints(scene.camera, f.keypoints), np.ones(len(f))]
        bearings.append(x / np.linalg.norm(x, axis=1, keepdims=True))
    return tracks, bearings


def test_refine_positions_with_points_recovers_centres(scene):
    rng = np.random.default_rng(4)
    sf = make_features(scene, rng)
    tracks, bearings = _tracks_and_bearings(scene, sf)
    n = scene.n_cams
    C = scene.centres
    start = C + rng.normal(scale=0.1 * scene.size, size=C.shape)
    assert _sim3_errors(start, C).mean() > 0.05 * scene.size
    edges = _ring_with_chords(n)
    out = refine_positions_with_points(scene.rotations, start, tracks, bearings, edges, _directions(scene, edges))
    assert out is not None and out.shape == (n, 3)
    assert _sim3_errors(out, C).max() < 1e-4 * scene.size
    np.testing.assert_allclose(out.mean(0), 0.0, atol=1e-9)
    assert np.linalg.norm(out, axis=1).mean() == pytest.approx(1.0)
    # the points alone fix the centres as well (no camera-camera edges)
    out2 = refine_positions_with_points(scene.rotations, start, tracks, bearings, np.zeros((0, 2)), np.zeros((0, 3)))
    assert out2 is not None and _sim3_errors(out2, C).max() < 1e-4 * scene.size


def test_refine_positions_with_points_needs_enough_tracks(scene):
    rng = np.random.default_rng(5)
    sf = make_features(scene, rng)
    tracks, bearings = _tracks_and_bearings(scene, sf)
    edges = _ring_with_chords(scene.n_cams)
    v = _directions(scene, edges)
    long = [t for t in tracks if len(t) >= 3]
    assert refine_positions_with_points(scene.rotations, scene.centres, long[:2], bearings, edges, v) is None
    short = [t[:2] for t in tracks]  # two-view tracks carry no scale: not used
    assert refine_positions_with_points(scene.rotations, scene.centres, short, bearings, edges, v) is None
    cfg = PointPositioningConfig(min_track_length=2)
    assert refine_positions_with_points(scene.rotations, scene.centres, short, bearings, edges, v, cfg) is not None
    # fewer than 3 cameras
    assert refine_positions_with_points(scene.rotations[:2], scene.centres[:2], [t[:2] for t in long], bearings[:2], edges[:1], v[:1]) is None
