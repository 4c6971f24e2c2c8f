"""The planar two-fold ambiguity (``stages.planar``): a pair whose matches lie on one plane takes the homography's
other pose where the third images vouch for it."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from prago_cli.geometry.rigid import Rigid3, relative_pose
from prago_cli.geometry.rotations import angle_between
from prago_cli.stages.planar import PlanarConfig, planar_alternative, resolve_planar_pairs
from prago_cli.types import BoxMatches, CameraSpec, PairGeometry

CAMERA = CameraSpec("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))


def _look_at(centre, target=(0.0, 0.0, 0.0)) -> Rigid3:
    """cam_from_world of a camera at ``centre`` looking at ``target`` (z forward, y down, world z up)."""
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Rigid3(R, -R @ c)


def _scene(off_plane: int = 0, seed: int = 0):
    """Three cameras over the ground plane z = 0; 300 points on it (and ``off_plane`` above it), each seen by all.
    Camera 1 moves towards the plane from camera 0: then both decompositions of their homography are in front of
    both cameras (with sideways motion the second one is not, and no solver would return it)."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-0.8, 0.8, (300, 2)), np.zeros(300)]
    if off_plane:
        X = np.r_[X, np.c_[rng.uniform(-0.5, 0.5, (off_plane, 2)), rng.uniform(0.2, 0.8, off_plane)]]
    poses = [_look_at((3.0, 0.5, 2.5)), _look_at((2.0, 1.0, 1.6), (0.2, 0.3, 0.0)), _look_at((1.0, 3.0, 2.6))]
    normalised = []
    for pose in poses:
        Xc = pose.apply(X)
        assert (Xc[:, 2] > 0).all()
        normalised.append(Xc[:, :2] / Xc[:, 2:3])
    return poses, normalised


def _pair(i, j, pose: Rigid3, n: int) -> PairGeometry:
    idx = np.arange(n)
    return PairGeometry(i=i, j=j, num_matches=n, box_matches=BoxMatches.empty(),
                        status="ok", cam2_from_cam1=pose, inlier_matches=np.stack([idx, idx], 1), num_used=n, num_inliers=n)


def _deg(R1, R2) -> float:
    return float(np.degrees(angle_between(R1[None], R2[None])[0]))


def _other_branch(x1, x2, truth: Rigid3) -> Rigid3:
    """The homography's physically valid decomposition that is not ``truth``: the pose a 5-point solver may return."""
    H, _ = cv2.findHomography(x1, x2, 0)
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    vis = cv2.filterHomographyDecompByVisibleRefpoints(Rs, ns, x1.reshape(-1, 1, 2).astype(np.float32), x2.reshape(-1, 1, 2).astype(np.float32))
    for k in np.asarray(vis).ravel():
        if _deg(Rs[k], truth.R) > 5:
            t = ts[k].ravel()
            return Rigid3(Rs[k], t / np.linalg.norm(t))
    raise AssertionError("no second decomposition")


def _pairs(poses, normalised, wrong01: bool):
    rel = {(i, j): relative_pose(poses[i], poses[j]) for i, j in [(0, 1), (0, 2), (1, 2)]}
    for p, r in rel.items():
        rel[p] = Rigid3(r.R, r.t / np.linalg.norm(r.t))
    if wrong01:
        rel[(0, 1)] = _other_branch(normalised[0], normalised[1], rel[(0, 1)])
    n = len(normalised[0])
    return {p: _pair(p[0], p[1], r, n) for p, r in rel.items()}, relative_pose(poses[0], poses[1])


def test_the_scene_is_ambiguous():
    poses, x = _scene()
    truth = relative_pose(poses[0], poses[1])
    other = _other_branch(x[0], x[1], Rigid3(truth.R, truth.t))
    assert _deg(other.R, truth.R) > 10  # the construction gives two poses far apart that both explain the plane


def test_a_wrong_planar_pose_is_replaced_by_the_one_the_third_image_vouches_for():
    poses, x = _scene()
    pairs, truth = _pairs(poses, x, wrong01=True)
    assert _deg(pairs[(0, 1)].cam2_from_cam1.R, truth.R) > 10
    out, report = resolve_planar_pairs(pairs, x, [CAMERA] * 3)
    assert report["planar_pairs"] == 3
    assert [c["pair"] for c in report["changed"]] == [(0, 1)]
    c = report["changed"][0]
    assert c["vouched_before"] == 0 and c["vouched_after"] == 300 and c["plane_share"] == 1.0
    assert _deg(out[(0, 1)].cam2_from_cam1.R, truth.R) < 0.01
    t = truth.t / np.linalg.norm(truth.t)
    assert float(out[(0, 1)].cam2_from_cam1.t @ t) > 0.9999
    assert out[(0, 1)].num_inliers == 300 and out[(0, 1)].status == "ok"
    assert out[(0, 2)] is pairs[(0, 2)] and out[(1, 2)] is pairs[(1, 2)]  # the others untouched
    assert pairs[(0, 1)].num_inliers == 300 and _deg(pairs[(0, 1)].cam2_from_cam1.R, truth.R) > 10  # the input kept


def test_a_right_planar_pose_stays():
    poses, x = _scene()
    pairs, _ = _pairs(poses, x, wrong01=False)
    out, report = resolve_planar_pairs(pairs, x, [CAMERA] * 3)
    assert report["planar_pairs"] == 3 and report["changed"] == []
    assert all(out[p] is pairs[p] for p in pairs)


def test_without_a_third_image_nothing_decides():
    poses, x = _scene()
    pairs, _ = _pairs(poses, x, wrong01=True)
    only = {(0, 1): pairs[(0, 1)]}
    out, report = resolve_planar_pairs(only, x, [CAMERA] * 3)
    assert report["planar_pairs"] == 1 and report["changed"] == [] and out[(0, 1)] is only[(0, 1)]


def test_off_the_plane_a_pair_is_not_planar():
    poses, x = _scene(off_plane=150)
    truth = relative_pose(poses[0], poses[1])
    g = _pair(0, 1, Rigid3(truth.R, truth.t / np.linalg.norm(truth.t)), len(x[0]))
    share, alt = planar_alternative(g, x[0], x[1], CAMERA.mean_focal)
    assert alt is None and 0.6 < share < 0.75  # 300 of 450 on the plane


def test_disabled_changes_nothing():
    poses, x = _scene()
    pairs, _ = _pairs(poses, x, wrong01=True)
    out, report = resolve_planar_pairs(pairs, x, [CAMERA] * 3, PlanarConfig(enabled=False))
    assert report == {"planar_pairs": 0, "changed": []} and out is pairs


def test_deterministic():
    poses, x = _scene()
    x = [v + np.random.default_rng(k).normal(0, 0.5 / 500, v.shape) for k, v in enumerate(x)]  # 0.5 px noise
    pairs, truth = _pairs(poses, x, wrong01=True)
    a, ra = resolve_planar_pairs(pairs, x, [CAMERA] * 3, seed=3)
    b, rb = resolve_planar_pairs(pairs, x, [CAMERA] * 3, seed=3)
    assert ra == rb and [c["pair"] for c in ra["changed"]] == [(0, 1)]
    assert np.array_equal(a[(0, 1)].cam2_from_cam1.R, b[(0, 1)].cam2_from_cam1.R)
    assert np.array_equal(a[(0, 1)].inlier_matches, b[(0, 1)].inlier_matches)
    assert _deg(a[(0, 1)].cam2_from_cam1.R, truth.R) < 0.5


@pytest.mark.parametrize("kw", [{"min_plane_share": 0.0}, {"min_plane_share": 1.5}, {"threshold_factor": 0}, {"triplet_max_deg": -1}, {"rounds": 0}])
def test_config_is_checked(kw):
    with pytest.raises(ValueError):
        PlanarConfig(**kw)
