"""Re-registration by PnP (``stages.registration``): a camera placed wrongly is placed again from the model's points."""

from __future__ import annotations

import dataclasses

import numpy as np

from model_fixtures import exact_model
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.stages.registration import RegistrationConfig, correspondences_2d3d, reregister_cameras


def _matches(scene, n_cams):
    """Putative matches of every pair: keypoint p of one image to keypoint p of the other, where both see point p."""
    out = {}
    for i in range(n_cams):
        for j in range(i + 1, n_cams):
            p = np.flatnonzero(scene.visible[i] & scene.visible[j])
            out[(i, j)] = np.stack([p, p], 1).astype(np.int64)
    return out


def _misplaced(model, k, angle_deg=40.0):
    """``model`` with camera ``k`` turned by ``angle_deg`` and its observations gone from the tracks (as the adjustment's
    filter leaves a camera whose observations reproject far off)."""
    pose = model.cam_from_world[k]
    turned = Rigid3(so3_exp(np.deg2rad(angle_deg) * np.array([0.0, 0.6, 0.8])) @ pose.R, pose.t + np.array([0.3, 0.0, 0.0]))
    tracks, keep = [], []
    for p, t in enumerate(model.tracks):
        t = t[t[:, 0] != k]
        if len(t) >= 2:
            tracks.append(t)
            keep.append(p)
    poses = dict(model.cam_from_world)
    poses[k] = turned
    return dataclasses.replace(model, cam_from_world=poses, tracks=tracks, points_xyz=model.points_xyz[keep],
                               points_rgb=model.points_rgb[keep], points_error=model.points_error[keep])


def _angle_deg(R1, R2):
    return float(np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def test_a_misplaced_camera_is_placed_again_and_the_others_keep_their_poses():
    scene, images, features, model = exact_model(n_cams=6, n_points=300, noise_px=0.3)
    wrong = _misplaced(model, 5)
    reg = reregister_cameras(wrong, scene.cameras, features, _matches(scene, 6))
    assert reg.replaced == [5]
    assert _angle_deg(reg.cam_from_world[5].R, scene.cam_from_world[5].R) < 0.1
    assert np.linalg.norm(reg.cam_from_world[5].centre() - scene.cam_from_world[5].centre()) < 0.01 * np.linalg.norm(
        scene.cam_from_world[5].centre())
    assert reg.inliers_before[5] == 0 and reg.inliers_after[5] >= 100
    for k in range(5):  # right cameras: the very same poses
        assert reg.cam_from_world[k] is wrong.cam_from_world[k]
    again = reregister_cameras(wrong, scene.cameras, features, _matches(scene, 6))  # deterministic
    assert np.array_equal(again.cam_from_world[5].R, reg.cam_from_world[5].R)
    assert np.array_equal(again.cam_from_world[5].t, reg.cam_from_world[5].t)


def test_a_camera_whose_matches_are_wrong_is_not_moved():
    scene, images, features, model = exact_model(n_cams=6, n_points=300, noise_px=0.3)
    wrong = _misplaced(model, 5)
    rng = np.random.default_rng(0)
    matches = _matches(scene, 6)
    for (i, j), m in matches.items():  # camera 5's matches point at random keypoints of the other image
        if j == 5:
            matches[(i, j)] = np.stack([rng.permutation(m[:, 0]), m[:, 1]], 1)
    reg = reregister_cameras(wrong, scene.cameras, features, matches)
    assert reg.replaced == []
    assert reg.cam_from_world[5] is wrong.cam_from_world[5]


def test_the_gain_rule_and_the_switch():
    scene, images, features, model = exact_model(n_cams=6, n_points=300, noise_px=0.3)
    # a camera that is right: PnP finds no more inliers than it has, nothing moves
    reg = reregister_cameras(model, scene.cameras, features, _matches(scene, 6))
    assert reg.replaced == [] and all(reg.inliers_before[k] > 100 for k in range(6))
    wrong = _misplaced(model, 5)
    off = reregister_cameras(wrong, scene.cameras, features, _matches(scene, 6), RegistrationConfig(enabled=False))
    assert off.replaced == [] and off.inliers_before == {}
    too_few = reregister_cameras(wrong, scene.cameras, features, _matches(scene, 6), RegistrationConfig(min_inliers=10_000))
    assert too_few.replaced == []


def test_correspondences_come_from_the_tracks_of_the_other_images():
    scene, images, features, model = exact_model(n_cams=5, n_points=150)
    kp, pt = correspondences_2d3d(model, 0, features, _matches(scene, 5))
    assert len(kp) > 0
    # keypoint p of image 0 is point p's projection: each correspondence names the track that holds point p
    for a, b in zip(kp, pt):
        assert int(a) in model.tracks[b][:, 1]
        assert np.sum(model.tracks[b][:, 0] != 0) >= 2  # seen by at least two other images
    assert len(np.unique(np.stack([kp, pt], 1), axis=0)) == len(kp)  # no pair twice


def test_two_cameras_that_vouch_only_for_each_other_are_not_trusted():
    """A point seen by the tested image and one other gives no correspondence: two wrong cameras that agree with each
    other (their shared tracks) must not keep each other's poses or set them."""
    scene, images, features, model = exact_model(n_cams=6, n_points=300)
    both = [p for p, t in enumerate(model.tracks) if {4, 5} <= set(t[:, 0].tolist()) and len(t) > 2][:20]
    assert len(both) == 20
    for p in both:  # these points now seen by cameras 4 and 5 only
        model.tracks[p] = model.tracks[p][np.isin(model.tracks[p][:, 0], [4, 5])]
    kp, pt = correspondences_2d3d(model, 5, features, _matches(scene, 6))
    assert len(pt) > 0 and not set(pt.tolist()) & set(both)
