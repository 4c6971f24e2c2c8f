"""Tests of prago_cli.stages.triangulation: tracks, multi-view triangulation and pose-based match verification."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.geometry.rigid import Rigid3
from prago_cli.stages.triangulation import (
    TriangulationConfig,
    build_tracks,
    sampson_error_px,
    triangulate_fixed_tracks,
    triangulate_tracks,
    verify_matches_with_poses,
)
from prago_cli.stages.two_view import normalise_keypoints
from synthetic import FOCAL, look_at, make_features, make_scene, pinhole_camera


# ----------------------------------------------------------------------------------- build_tracks


def test_build_tracks_merges_chains_across_pairs():
    pairs = {
        (0, 1): np.array([[0, 5], [1, 6]]),
        (1, 2): np.array([[5, 7], [9, 2]]),
        (2, 3): np.array([[7, 1]]),
    }
    tracks, dropped = build_tracks([3, 10, 8, 2], pairs)
    assert dropped == 0
    as_sets = sorted(sorted(map(tuple, t.tolist())) for t in tracks)
    assert as_sets == [
        [(0, 0), (1, 5), (2, 7), (3, 1)],  # a chain over three pairs
        [(0, 1), (1, 6)],
        [(1, 9), (2, 2)],
    ]
    for t in tracks:
        assert t.dtype == np.int64 and t.shape[1] == 2
        assert np.all(np.diff(t[:, 0]) > 0)  # sorted by image, one keypoint per image


def test_build_tracks_drops_tracks_with_two_keypoints_in_one_image():
    pairs = {
        (0, 1): np.array([[1, 2], [4, 4]]),
        (1, 2): np.array([[2, 4]]),
        (0, 2): np.array([[9, 4]]),  # keypoints 1 and 9 of image 0 end up in one track
    }
    tracks, dropped = build_tracks([10, 10, 10], pairs)
    assert dropped == 1
    assert [t.tolist() for t in tracks] == [[[0, 4], [1, 4]]]


def test_build_tracks_empty():
    assert build_tracks([5, 5], {}) == ([], 0)
    assert build_tracks([5, 5], {(0, 1): np.zeros((0, 2), np.int64)}) == ([], 0)
    assert build_tracks([0, 0], {(0, 1): np.zeros((0, 2), np.int64)}) == ([], 0)


def test_build_tracks_on_a_scene_recovers_the_points():
    rng = np.random.default_rng(11)
    scene = make_scene(rng, n_cams=4, n_points=120)
    sf = make_features(scene, rng, n_distractors=10)
    pairs = {(i, j): sf.gt_matches(i, j) for i in range(4) for j in range(i + 1, 4)}
    tracks, dropped = build_tracks([len(f) for f in sf.features], pairs)
    assert dropped == 0
    assert len(tracks) == int(np.sum(scene.visible.sum(0) >= 2))
    for t in tracks:
        pids = {int(sf.point_ids[k][q]) for k, q in t}
        assert len(pids) == 1
        assert len(t) == int(scene.visible[:, pids.pop()].sum())


# ----------------------------------------------------------------------------------- triangulate_tracks


def sf_pid(exact, track: np.ndarray) -> int:
    """The 3D point of a track's first observation."""
    sf = exact[1]
    return int(sf.point_ids[int(track[0, 0])][int(track[0, 1])])


@pytest.fixture(scope="module")
def exact():
    rng = np.random.default_rng(13)
    scene = make_scene(rng, n_cams=5, n_points=200)
    sf = make_features(scene, rng)
    lookup = [{int(p): k for k, p in enumerate(ids) if p >= 0} for ids in sf.point_ids]
    tracks, pids = [], []
    for p in range(len(scene.points)):
        t = [(k, lookup[k][p]) for k in range(scene.n_cams) if p in lookup[k]]
        if len(t) >= 2:
            tracks.append(np.array(t, dtype=np.int64))
            pids.append(p)
    keypoints = [f.keypoints for f in sf.features]
    normalised = [normalise_keypoints(scene.camera, kp) for kp in keypoints]
    poses = dict(enumerate(scene.cam_from_world))
    return scene, sf, tracks, np.array(pids), keypoints, normalised, poses


def test_triangulate_tracks_exact(exact):
    scene, _, tracks, pids, keypoints, normalised, poses = exact
    X, kept, err = triangulate_tracks(tracks, scene.cameras, keypoints, normalised, poses, TriangulationConfig(min_track_length=2))
    assert len(X) == len(kept) == len(err) == len(tracks)
    # every track comes back whole (the output order is not the input order)
    assert sorted(map(lambda t: t.tobytes(), kept)) == sorted(map(lambda t: t.tobytes(), tracks))
    pid = np.array([sf_pid(exact, t) for t in kept])
    np.testing.assert_allclose(X, scene.points[pid], atol=1e-8)
    assert err.max() < 1e-6


def test_triangulate_removes_an_outlier_observation(exact):
    scene, _, tracks, pids, keypoints, normalised, poses = exact
    k = next(n for n, t in enumerate(tracks) if len(t) == 5)
    track = tracks[k]
    cam, kp = track[2]
    kps = [p.copy() for p in keypoints]
    kps[cam][kp] += [30.0, -25.0]
    norm = [normalise_keypoints(scene.camera, p) for p in kps]
    X, kept, err = triangulate_tracks([track], scene.cameras, kps, norm, poses)
    assert len(X) == 1
    np.testing.assert_array_equal(kept[0], np.delete(track, 2, axis=0))
    np.testing.assert_allclose(X[0], scene.points[pids[k]], atol=1e-8)
    assert err[0] < 1e-6


def test_fixed_tracks_keep_every_observation(exact):
    """``--clean-tracks``: the tracks are given; an outlier stays (it was chosen elsewhere), only the poses'
    images count, and the points are exact where the observations are."""
    scene, _, tracks, pids, keypoints, normalised, poses = exact
    k = next(n for n, t in enumerate(tracks) if len(t) == 5)
    kps = [p.copy() for p in keypoints]
    cam, kp = tracks[k][2]
    kps[cam][kp] += [30.0, -25.0]
    norm = [normalise_keypoints(scene.camera, p) for p in kps]
    X, kept, err = triangulate_fixed_tracks(tracks, scene.cameras, kps, norm, poses)
    assert len(kept) == len(tracks) and sum(map(len, kept)) == sum(map(len, tracks))
    back = {t.tobytes(): n for n, t in enumerate(kept)}
    n = back[tracks[k].tobytes()]
    assert err[n] > 1.0  # the outlier is kept, and shows in the point's error
    others = [m for t, m in back.items() if m != n]
    pid = np.array([sf_pid(exact, kept[m]) for m in others])
    np.testing.assert_allclose(X[others], scene.points[pid], atol=1e-8)
    assert err[others].max() < 1e-6
    # an image without a pose: its observations go, and tracks left with one observation
    X2, kept2, _ = triangulate_fixed_tracks(tracks, scene.cameras, keypoints, normalised, {c: poses[c] for c in (0, 1)})
    assert all(set(t[:, 0]) == {0, 1} for t in kept2)
    assert len(kept2) == sum(1 for t in tracks if {0, 1} <= set(t[:, 0].tolist()))


def test_triangulate_rejects_points_behind_the_cameras():
    cam = pinhole_camera()
    poses = {0: look_at(np.array([0.0, -5, 1]), np.zeros(3)), 1: look_at(np.array([2.0, -5, 1]), np.zeros(3))}
    X_behind = np.array([[0.5, -10.0, 1.5], [1.0, -12.0, 0.5]])  # behind both cameras
    X_front = np.array([[0.3, 0.2, 0.1]])
    X = np.vstack([X_behind, X_front])
    kps, norm = [], []
    for k in range(2):
        Xc = poses[k].apply(X)
        assert np.all(Xc[:2, 2] < 0) and Xc[2, 2] > 0
        x = Xc[:, :2] / Xc[:, 2:]  # the mirrored projection of the points behind
        norm.append(x)
        kps.append(x * FOCAL + [cam.width / 2, cam.height / 2])
    tracks = [np.array([[0, p], [1, p]]) for p in range(3)]
    pts, kept, _ = triangulate_tracks(tracks, [cam, cam], kps, norm, poses)
    assert len(pts) == 1
    np.testing.assert_array_equal(kept[0], tracks[2])
    np.testing.assert_allclose(pts[0], X_front[0], atol=1e-9)


def test_triangulate_rejects_tiny_triangulation_angles():
    cam = pinhole_camera()
    poses = {0: look_at(np.array([0.0, -5, 0]), np.zeros(3)), 1: look_at(np.array([0.5, -5, 0]), np.zeros(3))}
    # baseline 0.5: at distance 5 the angle is ~5.7 deg, at distance 100 ~0.29 deg
    X = np.array([[0.25, 0.0, 0.0], [0.25, 95.0, 0.0]])
    kps, norm = [], []
    for k in range(2):
        Xc = poses[k].apply(X)
        x = Xc[:, :2] / Xc[:, 2:]
        norm.append(x)
        kps.append(x * FOCAL + [cam.width / 2, cam.height / 2])
    tracks = [np.array([[0, p], [1, p]]) for p in range(2)]
    pts, kept, _ = triangulate_tracks(tracks, [cam, cam], kps, norm, poses)
    assert len(pts) == 1 and kept[0].tolist() == [[0, 0], [1, 0]]
    pts, kept, _ = triangulate_tracks(tracks, [cam, cam], kps, norm, poses, TriangulationConfig(min_tri_angle_deg=0.1))
    assert len(pts) == 2
    np.testing.assert_allclose(pts, X, atol=1e-6)


def test_triangulate_min_track_length_and_unposed_images(exact):
    scene, _, tracks, pids, keypoints, normalised, poses = exact
    X, kept, _ = triangulate_tracks(tracks, scene.cameras, keypoints, normalised, poses,
                                    TriangulationConfig(min_track_length=5, short_tracks_below_observations=0))
    assert all(len(t) >= 5 for t in kept)
    assert len(kept) == sum(len(t) >= 5 for t in tracks)
    # observations in images without a pose are dropped before triangulation
    some = {k: poses[k] for k in (0, 1, 2)}
    X, kept, _ = triangulate_tracks(tracks, scene.cameras, keypoints, normalised, some, TriangulationConfig(min_track_length=2))
    assert all(set(t[:, 0].tolist()) <= {0, 1, 2} for t in kept)
    expected = sum(np.isin(t[:, 0], [0, 1, 2]).sum() >= 2 for t in tracks)
    assert len(kept) == expected


def test_two_view_tracks_only_where_an_image_needs_them(exact):
    """The default leaves two-view tracks out (min_track_length 3), except through an image that the longer
    tracks observe fewer than short_tracks_below_observations times: there its two-view tracks are kept."""
    scene, _, tracks, pids, keypoints, normalised, poses = exact
    X, kept, _ = triangulate_tracks(tracks, scene.cameras, keypoints, normalised, poses)
    n_long = sum(len(t) >= 3 for t in tracks)
    assert TriangulationConfig().min_track_length == 3 and n_long < len(tracks)
    seen = np.bincount(np.concatenate([t[:, 0] for t in tracks if len(t) >= 3]), minlength=scene.n_cams)
    assert seen.min() >= 100  # every image is well observed by the longer tracks: no two-view track is kept
    assert len(kept) == n_long and all(len(t) >= 3 for t in kept)
    # image 4 keeps 20 of its longer tracks (the others cut to their views in images 0 and 4): observed fewer
    # than 100 times by the longer ones, it gets its two-view tracks back, and no other image gets any
    thin = []
    for t in tracks:
        if 4 in t[:, 0] and len(t) >= 3 and len(thin) >= 20:
            t = t[np.isin(t[:, 0], [0, 4])]
        thin.append(t)
    X, kept, _ = triangulate_tracks(thin, scene.cameras, keypoints, normalised, poses)
    short = [t for t in kept if len(t) == 2]
    assert short and all(4 in t[:, 0] for t in short)
    assert len(short) == sum(len(t) == 2 and 4 in t[:, 0] for t in thin)
    assert sum(len(t) >= 3 for t in kept) == sum(len(t) >= 3 for t in thin)
    # off (0): two-view tracks never kept
    X, kept, _ = triangulate_tracks(thin, scene.cameras, keypoints, normalised, poses, TriangulationConfig(short_tracks_below_observations=0))
    assert all(len(t) >= 3 for t in kept)


def test_two_view_tracks_of_a_pair_the_longer_tracks_join_weakly(exact):
    """short_tracks_below_shared: the two-view tracks of a pair of images that fewer longer tracks join than the
    threshold are kept (a group of cameras held to the rest by a few dozen points), and no other pair's."""
    scene, _, tracks, pids, keypoints, normalised, poses = exact
    thin, joined = [], 0
    for t in tracks:  # 10 longer tracks join images 0 and 3; each other one that did loses its view in 3, or in 0,
        if {0, 3} <= set(t[:, 0].tolist()) and len(t) >= 3:  # or is split into a (0, 3) track and the rest
            cut = joined % 3 if joined >= 10 else None
            if cut == 0:
                t = t[t[:, 0] != 3]
            elif cut == 1:
                t = t[t[:, 0] != 0]
            elif cut == 2:
                two = np.isin(t[:, 0], [0, 3])
                thin.append(t[two])
                t = t[~two]
            joined += 1
        thin.append(t)
    long = [t for t in thin if len(t) >= 3]
    shared = {(a, b): sum({a, b} <= set(t[:, 0].tolist()) for t in long) for a in range(5) for b in range(a + 1, 5)}
    assert shared[(0, 3)] == 10 and min(v for k, v in shared.items() if k != (0, 3)) >= 20
    is_03 = lambda t: len(t) == 2 and set(t[:, 0].tolist()) == {0, 3}  # noqa: E731
    cfg = TriangulationConfig(short_tracks_below_observations=0, short_tracks_below_shared=20)
    X, kept, _ = triangulate_tracks(thin, scene.cameras, keypoints, normalised, poses, cfg)
    short = [t for t in kept if len(t) == 2]
    assert short and all(is_03(t) for t in short)
    assert len(short) == sum(is_03(t) for t in thin)
    assert sum(len(t) >= 3 for t in kept) == len(long)
    # at 10 (the pair shares exactly 10) or off (0), no two-view track is kept
    for below in (10, 0):
        cfg = TriangulationConfig(short_tracks_below_observations=0, short_tracks_below_shared=below)
        X, kept, _ = triangulate_tracks(thin, scene.cameras, keypoints, normalised, poses, cfg)
        assert all(len(t) >= 3 for t in kept)


def test_triangulate_with_noise_reports_reprojection_error():
    rng = np.random.default_rng(17)
    scene = make_scene(rng, n_cams=4, n_points=150)
    sf = make_features(scene, rng, noise_px=1.0)
    pairs = {(i, j): sf.gt_matches(i, j) for i in range(4) for j in range(i + 1, 4)}
    tracks, _ = build_tracks([len(f) for f in sf.features], pairs)
    kps = [f.keypoints for f in sf.features]
    norm = [normalise_keypoints(scene.camera, k) for k in kps]
    X, kept, err = triangulate_tracks(tracks, scene.cameras, kps, norm, dict(enumerate(scene.cam_from_world)))
    assert len(X) > 0.95 * len(tracks)
    assert 0.3 < np.median(err) < 1.5  # about the pixel noise
    assert np.all(err <= 4.0)
    pid = np.array([sf.point_ids[t[0, 0]][t[0, 1]] for t in kept])
    assert np.median(np.linalg.norm(X - scene.points[pid], axis=1)) < 0.005 * scene.size


def test_triangulate_empty():
    X, kept, err = triangulate_tracks([], [pinhole_camera()], [np.zeros((0, 2))], [np.zeros((0, 2))], {0: Rigid3.identity()})
    assert X.shape == (0, 3) and kept == [] and err.shape == (0,)


# ----------------------------------------------------------------------------------- verification, Sampson


def test_sampson_error_zero_on_exact_correspondences(exact):
    scene, sf, _, _, _, normalised, _ = exact
    for i, j in [(0, 1), (1, 4), (3, 2)]:
        m = sf.gt_matches(i, j)
        rel = scene.relative(i, j)
        e = sampson_error_px(normalised[i][m[:, 0]], normalised[j][m[:, 1]], rel, FOCAL)
        assert e.max() < 1e-9
        # the translation scale does not matter
        rel_scaled = Rigid3(rel.R, 7.5 * rel.t)
        np.testing.assert_allclose(sampson_error_px(normalised[i][m[:, 0]], normalised[j][m[:, 1]], rel_scaled, FOCAL), e, atol=1e-12)


def test_sampson_error_of_a_displaced_point(exact):
    scene, sf, _, _, keypoints, normalised, _ = exact
    i, j = 0, 1
    m = sf.gt_matches(i, j)[:50]
    rel = scene.relative(i, j)
    x1 = normalised[i][m[:, 0]]
    x2 = normalised[j][m[:, 1]]
    E = np.array([[0, -rel.t[2], rel.t[1]], [rel.t[2], 0, -rel.t[0]], [-rel.t[1], rel.t[0], 0]]) @ rel.R
    line = np.c_[x1, np.ones(len(x1))] @ E.T  # epipolar lines in image 2 (normalised)
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    delta_px = 3.0
    x2_off = x2 + normal * delta_px / FOCAL  # 3 px off the epipolar line in image 2
    e = sampson_error_px(x1, x2_off, rel, FOCAL)
    # the Sampson distance is a first-order geometric error: between delta / 2 and delta (both images may move)
    assert np.all(e > 0.4 * delta_px) and np.all(e <= delta_px + 1e-6)


def test_verify_matches_with_poses(exact):
    scene, sf, _, _, _, normalised, poses = exact
    rng = np.random.default_rng(19)
    matches = {}
    for i, j in [(0, 1), (0, 3), (2, 4)]:
        true = sf.gt_matches(i, j)
        wrong = true.copy()
        wrong[:, 1] = rng.permutation(true[:, 1])
        wrong = wrong[~sf.is_true_match(i, j, wrong)]
        matches[(i, j)] = np.vstack([true, wrong])
    focals = [FOCAL] * scene.n_cams
    out = verify_matches_with_poses(matches, normalised, poses, focals, 2.0)
    assert sorted(out) == sorted(matches)
    for (i, j), kept in out.items():
        ok = sf.is_true_match(i, j, kept)
        n_true = int(sf.is_true_match(i, j, matches[(i, j)]).sum())
        assert ok.sum() == n_true  # every true match kept
        n_wrong = len(matches[(i, j)]) - n_true
        assert (~ok).sum() < 0.05 * n_wrong  # nearly every wrong one dropped
    # pairs with an unposed image, or empty, are skipped
    partial = {k: poses[k] for k in (0, 1, 2)}
    out = verify_matches_with_poses(matches | {(1, 2): np.zeros((0, 2), np.int64)}, normalised, partial, focals, 2.0)
    assert sorted(out) == [(0, 1)]


def test_verify_skips_coincident_centres(exact):
    scene, sf, _, _, _, normalised, poses = exact
    same = {0: poses[0], 1: Rigid3(poses[1].R, poses[1].R @ -poses[0].centre())}  # camera 1 at camera 0's centre
    out = verify_matches_with_poses({(0, 1): sf.gt_matches(0, 1)}, normalised, same, [FOCAL] * 5, 2.0)
    assert out == {}
