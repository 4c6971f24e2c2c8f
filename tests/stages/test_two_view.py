"""Tests of prago_cli.stages.two_view on synthetic correspondences with exact relative poses."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.stages.box_association import BoxAssociationConfig
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.stages.two_view import (
    ALTERNATIVE_KINDS,
    TwoViewConfig,
    alternative_poses,
    config_for_images,
    estimate_all_pairs,
    estimate_pair,
    normalise_keypoints,
    pair_seed,
    probe_iterations,
    translation_given_rotation,
    triangulation_angles_deg,
)
from prago_cli.types import CameraSpec, ImageBoxes, ImageFeatures
from synthetic import direction_error_deg, make_boxes, make_features, make_scene, rotation_error_deg


def _corrupt(matches: np.ndarray, frac: float, n_j: int, rng: np.random.Generator) -> np.ndarray:
    """Replace the second keypoint of ``frac`` of the matches by a random one."""
    m = matches.copy()
    bad = rng.choice(len(m), int(round(frac * len(m))), replace=False)
    m[bad, 1] = rng.integers(0, n_j, len(bad))
    return m


@pytest.fixture(scope="module")
def noisy():
    rng = np.random.default_rng(101)
    scene = make_scene(rng, n_cams=6, n_points=600)
    sf = make_features(scene, rng, noise_px=0.5, n_distractors=40)
    boxes, _ = make_boxes(scene, rng, instances=True)
    return scene, sf, boxes


def _estimate(scene, sf, boxes, i, j, matches, camera=None, **kw):
    cam = camera or scene.camera
    return estimate_pair(i, j, cam, cam, sf.features[i], sf.features[j], matches, boxes[i], boxes[j], **kw)


@pytest.mark.parametrize("pair", [(0, 1), (0, 3), (1, 2), (2, 5), (3, 4)])
def test_estimate_pair_accuracy_with_noise_and_outliers(noisy, pair):
    scene, sf, boxes = noisy
    i, j = pair
    rng = np.random.default_rng(7 * i + j)
    matches = _corrupt(sf.gt_matches(i, j), 0.3, len(sf.features[j]), rng)
    true = sf.is_true_match(i, j, matches)
    g = _estimate(scene, sf, boxes, i, j, matches)
    assert g.status == "ok"
    assert g.pair == (i, j) and g.num_matches == len(matches)
    gt = scene.relative(i, j)  # cam_j_from_cam_i
    assert rotation_error_deg(g.cam2_from_cam1.R, gt.R) < 0.5
    assert direction_error_deg(g.cam2_from_cam1.t, gt.t) < 1.0
    assert np.linalg.norm(g.cam2_from_cam1.t) == pytest.approx(1.0)
    # inliers: nearly all true, and nearly all true matches found
    inl = sf.is_true_match(i, j, g.inlier_matches)
    assert inl.mean() > 0.97
    assert inl.sum() > 0.9 * true.sum()
    assert g.num_inliers == len(g.inlier_matches)
    # inlier matches are rows of the input
    rows = {tuple(r) for r in matches.tolist()}
    assert all(tuple(r) in rows for r in g.inlier_matches.tolist())
    # E is the essential matrix of the returned pose (up to scale)
    t = g.cam2_from_cam1.t
    E_pose = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ g.cam2_from_cam1.R
    E = g.E / np.linalg.norm(g.E)
    E_pose /= np.linalg.norm(E_pose)
    assert min(np.abs(E - E_pose).max(), np.abs(E + E_pose).max()) < 1e-6
    # the median triangulation angle is the angle of the true geometry
    assert 1.0 < g.median_tri_angle_deg < 120.0


def test_estimate_pair_triangulation_angle_matches_geometry(noisy):
    scene, sf, boxes = noisy
    i, j = 0, 2
    g = _estimate(scene, sf, boxes, i, j, sf.gt_matches(i, j))
    ci, cj = scene.centres[i], scene.centres[j]
    pts = scene.points[scene.common(i, j)]
    a, b = pts - ci, pts - cj
    ang = np.degrees(np.arccos(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)))
    assert g.median_tri_angle_deg == pytest.approx(np.median(ang), abs=0.5)


def test_estimate_pair_is_deterministic(noisy):
    scene, sf, boxes = noisy
    rng = np.random.default_rng(0)
    matches = _corrupt(sf.gt_matches(1, 4), 0.4, len(sf.features[4]), rng)
    a = _estimate(scene, sf, boxes, 1, 4, matches, seed=3)
    b = _estimate(scene, sf, boxes, 1, 4, matches, seed=3)
    np.testing.assert_array_equal(a.cam2_from_cam1.R, b.cam2_from_cam1.R)
    np.testing.assert_array_equal(a.cam2_from_cam1.t, b.cam2_from_cam1.t)
    np.testing.assert_array_equal(a.inlier_matches, b.inlier_matches)
    np.testing.assert_array_equal(a.E, b.E)
    assert a.num_inliers == b.num_inliers and a.median_tri_angle_deg == b.median_tri_angle_deg


def test_estimate_all_pairs_equals_estimate_pair(noisy):
    scene, sf, boxes = noisy
    matches = {(i, j): sf.gt_matches(i, j) for i, j in [(0, 1), (0, 2), (1, 2), (3, 5)]}
    seen = []
    out = estimate_all_pairs(scene.cameras, sf.features, matches, boxes, num_threads=2, seed=5, progress=lambda s, k, n: seen.append(k))
    assert list(out) == sorted(matches)
    assert seen == [1, 2, 3, 4]
    for (i, j), g in out.items():
        ref = _estimate(scene, sf, boxes, i, j, matches[(i, j)], seed=5)
        np.testing.assert_array_equal(g.cam2_from_cam1.R, ref.cam2_from_cam1.R)
        np.testing.assert_array_equal(g.inlier_matches, ref.inlier_matches)


def test_probe_iterations_hand_computed():
    cfg = TwoViewConfig()  # min_inliers 15, probe_confidence 0.99, max_iters 10000
    # 40 matches: an inlier ratio of 15/40, log(0.01) / log(1 - 0.375^5) = 618.7
    assert probe_iterations(40, cfg) == 619
    assert probe_iterations(15, cfg) == 50  # every match an inlier: the floor
    assert probe_iterations(200, cfg) == 0  # the probe would need more than max_iters: the full run only
    assert probe_iterations(40, TwoViewConfig(probe_confidence=0.0)) == 0
    assert probe_iterations(40, TwoViewConfig(probe_confidence=0.999)) > 619
    # min_inliers below probe_min_inliers is a valid setting (the probe then keeps only pairs under min_inliers);
    # 5 of 10 matches: log(0.01) / log(1 - 0.5^5) = 145.05
    assert probe_iterations(10, TwoViewConfig(min_inliers=5)) == 146


def test_the_probe_runs_from_probe_min_images():
    cfg = TwoViewConfig()  # probe_min_images 16
    assert config_for_images(cfg, 8).probe_confidence == 0.0
    assert config_for_images(cfg, 16) is cfg and config_for_images(cfg, 30).probe_confidence == 0.99
    assert config_for_images(TwoViewConfig(probe_min_images=0), 2).probe_confidence == 0.99


def test_probe_leaves_supported_pairs_to_the_full_run(noisy):
    scene, sf, boxes = noisy
    matches = _corrupt(sf.gt_matches(0, 3), 0.5, len(sf.features[3]), np.random.default_rng(4))
    probed = _estimate(scene, sf, boxes, 0, 3, matches, seed=2)
    full = _estimate(scene, sf, boxes, 0, 3, matches, cfg=TwoViewConfig(probe_confidence=0.0), seed=2)
    assert not probed.probe_only and not full.probe_only and probed.status == "ok"
    np.testing.assert_array_equal(probed.cam2_from_cam1.R, full.cam2_from_cam1.R)
    np.testing.assert_array_equal(probed.inlier_matches, full.inlier_matches)


def test_probe_answers_for_unrelated_views(noisy):
    scene, sf, boxes = noisy
    matches = sf.unrelated_matches(0, 1, 40, seed=3)
    cfg = TwoViewConfig()
    g = _estimate(scene, sf, boxes, 0, 1, matches, cfg=cfg, seed=2)
    assert len(g.box_matches) >= 3  # it reaches the solver
    assert g.probe_only and g.status in ("few_inliers", "ransac_failed") and g.num_inliers < cfg.probe_min_inliers
    # the answer is USAC's with the probe's budget and the pair's own seed
    short = _estimate(scene, sf, boxes, 0, 1, matches, cfg=TwoViewConfig(max_iters=probe_iterations(40, cfg), probe_confidence=0.0), seed=2)
    assert not short.probe_only and short.num_inliers == g.num_inliers
    np.testing.assert_array_equal(short.inlier_matches, g.inlier_matches)
    off = _estimate(scene, sf, boxes, 0, 1, matches, cfg=TwoViewConfig(probe_confidence=0.0), seed=2)
    assert not off.probe_only and off.status in ("few_inliers", "ransac_failed")


def test_pair_seed_depends_on_the_pair():
    seeds = {pair_seed(0, i, j) for i in range(6) for j in range(i + 1, 6)}
    assert len(seeds) == 15
    assert pair_seed(1, 0, 1) != pair_seed(0, 0, 1)
    assert 0 <= pair_seed(10**12, 3, 4) <= 0x7FFFFFFF


# ----------------------------------------------------------------------------------- status values


def test_status_few_boxes(noisy):
    scene, sf, boxes = noisy
    no_inst = [ImageBoxes(b.xyxy, b.scores, b.labels, [None] * len(b)) for b in boxes]
    g = _estimate(scene, sf, no_inst, 0, 1, np.zeros((0, 2), np.int64))
    assert g.status == "few_boxes" and g.cam2_from_cam1 is None and len(g.box_matches) == 0
    # two matched boxes are not enough for an edge (min_box_matches = 3)
    two = []
    for b in boxes:  # the boxes of objects 0 and 1 only
        k = [n for n, inst in enumerate(b.instances) if inst in ("obj0", "obj1")]
        two.append(ImageBoxes(b.xyxy[k], b.scores[k], [b.labels[n] for n in k], [b.instances[n] for n in k]))
    g = _estimate(scene, sf, two, 0, 1, sf.gt_matches(0, 1))
    assert g.status == "few_boxes"
    g = _estimate(scene, sf, two, 0, 1, sf.gt_matches(0, 1), box_cfg=BoxAssociationConfig(min_box_matches=1))
    assert g.status == "ok"


def test_status_few_matches(noisy):
    scene, sf, boxes = noisy
    m = sf.gt_matches(0, 1)[:10]
    g = _estimate(scene, sf, boxes, 0, 1, m)  # declared instances match the boxes, but 10 < 15 matches
    assert len(g.box_matches) >= 3
    assert g.status == "few_matches" and g.num_matches == 10 and g.cam2_from_cam1 is None


def test_status_few_matches_inside_boxes(noisy):
    scene, sf, boxes = noisy
    distractors = [np.flatnonzero(p < 0) for p in sf.point_ids[:2]]
    n = min(len(distractors[0]), len(distractors[1]), 30)
    outside = np.stack([distractors[0][:n], distractors[1][:n]], 1)
    inside_boxes = sf.gt_matches(0, 1)[:8]
    m = np.vstack([inside_boxes, outside])
    g = _estimate(scene, sf, boxes, 0, 1, m, cfg=TwoViewConfig(keypoints="in_boxes"))
    assert g.status == "few_matches"
    assert g.num_matches == len(m)
    assert 8 <= g.num_used < 15  # only the matches inside matched boxes are used


def test_keypoints_all_uses_every_match(noisy):
    scene, sf, boxes = noisy
    m = sf.gt_matches(0, 1)
    g_all = _estimate(scene, sf, boxes, 0, 1, m, cfg=TwoViewConfig(keypoints="all"))
    g_box = _estimate(scene, sf, boxes, 0, 1, m, cfg=TwoViewConfig(keypoints="in_boxes"))
    assert TwoViewConfig().keypoints == "all"  # the default: every putative match goes to the solver
    assert g_all.num_used == len(m)
    assert g_box.num_used <= len(m)
    assert g_all.status == g_box.status == "ok"


def test_status_few_inliers_keeps_the_pose(noisy):
    scene, sf, boxes = noisy
    g = _estimate(scene, sf, boxes, 0, 1, sf.gt_matches(0, 1), cfg=TwoViewConfig(min_inliers=100000))
    assert g.status == "few_inliers"
    assert g.cam2_from_cam1 is not None and g.num_inliers > 100


@pytest.mark.parametrize("method", ["magsac", "accurate", "msac"])
def test_methods_are_accurate_without_noise(method):
    rng = np.random.default_rng(8)
    scene = make_scene(rng, n_cams=3, n_points=300)
    sf = make_features(scene, rng)
    boxes, _ = make_boxes(scene, rng)
    g = _estimate(scene, sf, boxes, 0, 2, sf.gt_matches(0, 2), cfg=TwoViewConfig(method=method))
    gt = scene.relative(0, 2)
    assert g.status == "ok"
    assert rotation_error_deg(g.cam2_from_cam1.R, gt.R) < 0.05
    assert direction_error_deg(g.cam2_from_cam1.t, gt.t) < 0.05
    assert g.num_inliers >= 0.98 * len(sf.gt_matches(0, 2))


# ----------------------------------------------------------------------------------- distortion


def test_normalise_keypoints_inverts_projection(rng):
    cam = CameraSpec("SIMPLE_RADIAL", 640, 480, (500.0, 321.0, 239.0, -0.12))
    x = rng.uniform(-0.5, 0.5, (50, 2))
    uv = np.asarray(cam.to_pycolmap().img_from_cam(np.c_[x, np.ones(50)]))
    np.testing.assert_allclose(normalise_keypoints(cam, uv), x, atol=1e-9)
    pin = CameraSpec("PINHOLE", 640, 480, (500.0, 510.0, 320.0, 240.0))
    uv = rng.uniform(0, 640, (10, 2))
    np.testing.assert_allclose(normalise_keypoints(pin, uv), (uv - [320, 240]) / [500, 510], atol=1e-12)
    assert normalise_keypoints(cam, np.zeros((0, 2))).shape == (0, 2)


def test_simple_radial_camera_is_undistorted():
    rng = np.random.default_rng(55)
    cam = CameraSpec("SIMPLE_RADIAL", 640, 480, (525.0, 320.0, 240.0, -0.15))
    scene = make_scene(rng, n_cams=3, n_points=600, camera=cam)
    sf = make_features(scene, rng, noise_px=0.5)
    boxes, _ = make_boxes(scene, rng)
    i, j = 0, 1
    matches = _corrupt(sf.gt_matches(i, j), 0.3, len(sf.features[j]), rng)
    gt = scene.relative(i, j)
    g = _estimate(scene, sf, boxes, i, j, matches, camera=cam)
    assert g.status == "ok"
    assert rotation_error_deg(g.cam2_from_cam1.R, gt.R) < 0.5
    assert direction_error_deg(g.cam2_from_cam1.t, gt.t) < 1.0
    assert sf.is_true_match(i, j, g.inlier_matches).sum() > 0.85 * sf.is_true_match(i, j, matches).sum()
    # ignoring the distortion is clearly worse
    pin = CameraSpec("PINHOLE", 640, 480, (525.0, 525.0, 320.0, 240.0))
    g_pin = _estimate(scene, sf, boxes, i, j, matches, camera=pin)
    assert g_pin.num_inliers < g.num_inliers
    assert rotation_error_deg(g_pin.cam2_from_cam1.R, gt.R) > 3 * rotation_error_deg(g.cam2_from_cam1.R, gt.R)


# ----------------------------------------------------------------------------------- triangulation angles


def test_triangulation_angles_hand_computation():
    b, d = 1.0, 4.0
    # camera 2 one unit to the right of camera 1, same orientation: x2 = x1 - (b, 0, 0)
    rel = Rigid3(np.eye(3), np.array([-b, 0.0, 0.0]))
    X = np.array([[b / 2, 0.0, d], [0.0, 0.0, d], [b / 2, 1.0, 2 * d]])
    x1 = X[:, :2] / X[:, 2:]
    X2 = rel.apply(X)
    x2 = X2[:, :2] / X2[:, 2:]
    ang = triangulation_angles_deg(rel, x1, x2)
    expected0 = np.degrees(2 * np.arctan(b / 2 / d))
    expected1 = np.degrees(np.arctan(b / d))
    v1, v2 = X[2], X[2] - np.array([b, 0, 0])
    expected2 = np.degrees(np.arccos(v1 @ v2 / np.linalg.norm(v1) / np.linalg.norm(v2)))
    np.testing.assert_allclose(ang, [expected0, expected1, expected2], atol=1e-9)
    assert triangulation_angles_deg(rel, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0,)


def test_triangulation_angles_general_pose(rng):
    R = so3_exp(0.3 * rng.normal(size=3))
    rel = Rigid3(R, rng.normal(size=3))
    c2 = rel.inverse().t
    X = np.c_[rng.uniform(-1, 1, (30, 2)), rng.uniform(3, 8, 30)]
    X2 = rel.apply(X)
    keep = X2[:, 2] > 0.1
    X, X2 = X[keep], X2[keep]
    ang = triangulation_angles_deg(rel, X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:])
    a, b = X, X - c2
    expected = np.degrees(np.arccos(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)))
    np.testing.assert_allclose(ang, expected, atol=1e-7)


# ----------------------------------------------------------------------------------- translation given rotation


def _depths(rel: Rigid3, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N, 2) depths along both rays of the least-squares (midpoint) triangulation: s1 r1 ~ c2 + s2 R^T r2."""
    c2 = rel.inverse().t
    out = []
    for a, b in zip(x1, x2):
        r1 = np.r_[a, 1.0]
        r2 = rel.R.T @ np.r_[b, 1.0]
        s, *_ = np.linalg.lstsq(np.stack([r1, -r2], 1), c2, rcond=None)
        out.append(s)
    return np.array(out).reshape(-1, 2)


@pytest.fixture(scope="module")
def known_rotation():
    rng = np.random.default_rng(61)
    scene = make_scene(rng, n_cams=2, n_points=300)
    sf = make_features(scene, rng)
    m = sf.gt_matches(0, 1)
    x1 = normalise_keypoints(scene.camera, sf.features[0].keypoints[m[:, 0]])
    x2 = normalise_keypoints(scene.camera, sf.features[1].keypoints[m[:, 1]])
    return scene, x1, x2


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_translation_given_rotation_exact(known_rotation, seed):
    scene, x1, x2 = known_rotation
    rng = np.random.default_rng(seed)
    gt = scene.relative(0, 1)
    n_out = 60
    wrong = rng.permutation(len(x2))[:n_out]
    ax1 = np.vstack([x1, x1[:n_out]])
    ax2 = np.vstack([x2, x2[wrong]])  # wrong partners (almost never on the epipolar line)
    t, mask = translation_given_rotation(ax1, ax2, gt.R, 525.0, seed=seed)
    assert t is not None and np.linalg.norm(t) == pytest.approx(1.0)
    assert direction_error_deg(t, gt.t) < 1e-3  # sign included
    assert mask[: len(x1)].mean() > 0.98
    assert mask[len(x1):].mean() < 0.1
    t1, m1 = translation_given_rotation(x1[:1], x2[:1], gt.R, 525.0)  # one correspondence: no solution
    assert t1 is None and m1.shape == (1,) and not m1.any()


def test_translation_given_rotation_inliers_are_in_front(known_rotation):
    scene, x1, x2 = known_rotation
    rng = np.random.default_rng(0)
    gt = scene.relative(0, 1)
    # 30 correspondences on the epipolar lines whose point lies behind camera 1 but in front of camera 2
    K = 30
    X1 = np.c_[x1[:K], np.ones(K)] * -rng.uniform(1, 5, K)[:, None]
    X2 = gt.apply(X1)
    ok = X2[:, 2] > 0
    ax1 = np.vstack([x1, x1[:K][ok]])
    ax2 = np.vstack([x2, X2[ok, :2] / X2[ok, 2:]])
    for seed in range(10):
        t, mask = translation_given_rotation(ax1, ax2, gt.R, 525.0, seed=seed)
        d = _depths(Rigid3(gt.R, t), ax1[mask], ax2[mask])
        assert np.all(d > 0), f"seed {seed}: {int(np.sum(~np.all(d > 0, 1)))} inliers behind a camera"


# ------------------------------------------------------------------------------------------ alternative poses


def _two_models(seed: int = 0):
    """A pair whose matches hold two models: 60 true matches inside a box in both images (left half of image 1),
    and 150 matches of a wrong relative pose outside any box (right half), so the 5-point on all matches finds the
    wrong one. Returns (camera, features i, j, matches, boxes i, j, the true and the wrong cam2_from_cam1)."""
    rng = np.random.default_rng(seed)
    cam = CameraSpec("PINHOLE", 640, 480, (525.0, 525.0, 320.0, 240.0), source="user")
    true = Rigid3(so3_exp(np.radians([2.0, -15.0, 1.0])), np.array([0.9, 0.05, 0.1]))
    wrong = Rigid3(so3_exp(np.radians([-8.0, 25.0, 6.0])), np.array([-0.3, 0.4, 0.85]))

    def points(u_lo, u_hi, n):
        u, v = rng.uniform(u_lo, u_hi, n), rng.uniform(60, 420, n)
        z = rng.uniform(4.0, 6.0, n)
        return np.stack([(u - 320.0) / 525.0 * z, (v - 240.0) / 525.0 * z, z], 1)

    def proj(pose, X):
        Y = X @ pose.R.T + pose.t
        return 525.0 * Y[:, :2] / Y[:, 2:] + np.array([320.0, 240.0])

    XA, XB = points(40, 280, 60), points(380, 600, 150)
    k1 = np.concatenate([proj(Rigid3.identity(), XA), proj(Rigid3.identity(), XB)]) + rng.normal(0, 0.3, (210, 2))
    k2 = np.concatenate([proj(true, XA), proj(wrong, XB)]) + rng.normal(0, 0.3, (210, 2))

    def feats(k):
        n = len(k)
        return ImageFeatures(keypoints=k, descriptors=np.zeros((n, 128), np.float32), scales=np.ones(n, np.float32),
                             orientations=np.zeros(n, np.float32), colors=np.zeros((n, 3), np.uint8))

    def box(k):
        lo, hi = k[:60].min(0) - 5, k[:60].max(0) + 5
        assert not np.any(np.all((k[60:] > lo) & (k[60:] < hi), axis=1)), "the wrong model's matches must lie outside the box"
        return ImageBoxes(np.array([[lo[0], lo[1], hi[0], hi[1]]]), np.ones(1))

    matches = np.stack([np.arange(210), np.arange(210)], 1)
    return cam, feats(k1), feats(k2), matches, box(k1), box(k2), true, wrong


def test_alternative_poses_find_the_model_inside_the_boxes():
    cam, f1, f2, m, b1, b2, true, wrong = _two_models()
    box_cfg = BoxAssociationConfig(min_box_matches=1)
    g = estimate_pair(0, 1, cam, cam, f1, f2, m, b1, b2, box_cfg=box_cfg, seed=3)
    assert g.status == "ok" and rotation_error_deg(g.cam2_from_cam1.R, wrong.R) < 0.5  # all matches: the wrong model
    alts = alternative_poses(g, cam, cam, f1, f2, m, b1, b2, seed=3)
    kinds = [k for k, _ in alts]
    # in_boxes and second both find the true model; the second of them is the same pose, so it is not repeated;
    # loose (3x the threshold on all matches) finds the wrong one again, which is the pair's own pose
    assert kinds == ["in_boxes"]
    a = alts[0][1]
    assert rotation_error_deg(a.cam2_from_cam1.R, true.R) < 0.5 and direction_error_deg(a.cam2_from_cam1.t, true.t) < 2.0
    assert a.status == "ok" and a.num_used == 60 and a.num_inliers == len(a.inlier_matches) >= 55
    assert set(a.inlier_matches[:, 0].tolist()) <= set(range(60))  # only the true matches
    assert (a.i, a.j, a.num_matches) == (g.i, g.j, g.num_matches) and a.reliability is None
    assert g.cam2_from_cam1.R is not a.cam2_from_cam1.R and rotation_error_deg(g.cam2_from_cam1.R, wrong.R) < 0.5  # input kept
    second = alternative_poses(g, cam, cam, f1, f2, m, b1, b2, seed=3, kinds=("second",))
    assert [k for k, _ in second] == ["second"] and rotation_error_deg(second[0][1].cam2_from_cam1.R, true.R) < 0.5
    again = alternative_poses(g, cam, cam, f1, f2, m, b1, b2, seed=3)
    assert np.array_equal(again[0][1].cam2_from_cam1.R, a.cam2_from_cam1.R)  # deterministic
    assert np.array_equal(again[0][1].inlier_matches, a.inlier_matches)


def test_alternative_poses_of_a_pair_without_a_pose_and_unknown_kinds():
    cam, f1, f2, m, b1, b2, _, _ = _two_models(1)
    g = estimate_pair(0, 1, cam, cam, f1, f2, m, b1, b2, box_cfg=BoxAssociationConfig(min_box_matches=1))
    assert set(ALTERNATIVE_KINDS) == {"in_boxes", "loose", "second"}
    import dataclasses

    assert alternative_poses(dataclasses.replace(g, cam2_from_cam1=None), cam, cam, f1, f2, m, b1, b2) == []
    with pytest.raises(ValueError, match="unknown alternative kind"):
        alternative_poses(g, cam, cam, f1, f2, m, b1, b2, kinds=("twisted",))
