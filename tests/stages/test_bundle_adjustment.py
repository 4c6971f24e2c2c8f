"""``prago run --bundle-adjust``'s stage: observation filtering and pycolmap's bundle adjustment of one model."""

from __future__ import annotations

import dataclasses

import numpy as np

from model_fixtures import exact_model
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.stages.bundle_adjustment import BundleAdjustConfig, bundle_adjust_model, filter_observations
from synthetic import align_rotations


def test_filter_observations_drops_what_reprojects_badly():
    scene, images, features, model = exact_model()
    long, short = [k for k, t in enumerate(model.tracks) if len(t) >= 3][:2]
    model.tracks[short] = model.tracks[short][:2]  # a point seen twice
    img, kp = model.tracks[long][0]
    features[int(img)].keypoints[int(kp)] += np.array([20.0, 0.0])  # one observation 20 px off
    img2, kp2 = model.tracks[short][0]
    features[int(img2)].keypoints[int(kp2)] += np.array([0.0, 30.0])  # a 2-view point loses one of its two
    out, removed = filter_observations(model, scene.cameras, features, max_error_px=4.0)
    assert removed == 3  # the 20 px observation, and both observations of the 2-view point
    assert len(out.tracks) == len(model.tracks) - 1
    kept = {tuple(map(int, o)) for t in out.tracks for o in t}
    assert (int(img), int(kp)) not in kept and (int(img2), int(kp2)) not in kept
    assert np.all(out.points_error < 1e-6)


def _perturbed(model, rng, rot_rad=0.01, shift=0.03):
    poses = {}
    for k, p in model.cam_from_world.items():
        R = so3_exp(rng.normal(0, rot_rad, 3)) @ p.R
        poses[k] = Rigid3(R, p.t + rng.normal(0, shift, 3))
    return dataclasses.replace(model, cam_from_world=poses)


def test_bundle_adjustment_recovers_the_poses_with_known_intrinsics():
    scene, images, features, model = exact_model(n_cams=6, n_points=300, noise_px=0.3)
    start = _perturbed(model, np.random.default_rng(1))
    out, cameras = bundle_adjust_model(start, images, scene.cameras, features, BundleAdjustConfig(enabled=True))
    R_gt = np.array([p.R for p in scene.cam_from_world])
    before = align_rotations(np.array([start.cam_from_world[k].R for k in model.image_ids]), R_gt)
    after = align_rotations(np.array([out.cam_from_world[k].R for k in model.image_ids]), R_gt)
    assert np.mean(after) < 0.1 * np.mean(before) and np.mean(after) < 0.1  # degrees
    assert float(out.points_error.mean()) < 0.6  # the 0.3 px noise
    assert cameras == scene.cameras  # user intrinsics stay fixed


def test_guessed_intrinsics_are_refined():
    scene, images, features, model = exact_model(n_cams=6, n_points=300, noise_px=0.3)
    true_f = scene.camera.params[0]
    guessed = [dataclasses.replace(c, params=(true_f * 1.05, true_f * 1.05, *c.params[2:]), source="guessed") for c in scene.cameras]
    out, cameras = bundle_adjust_model(model, images, guessed, features, BundleAdjustConfig(enabled=True))
    assert all(not c.known for c in guessed)
    assert all(abs(c.params[0] - true_f) < abs(guessed[0].params[0] - true_f) for c in cameras)
    kept, _ = bundle_adjust_model(model, images, guessed, features, BundleAdjustConfig(enabled=True, refine_intrinsics="no"))
    assert all(abs(c.params[0] - true_f * 1.05) < 1e-9 for c in _)
