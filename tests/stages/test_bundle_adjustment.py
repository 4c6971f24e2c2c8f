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


def _with_biased_observations(seed=4, share=0.3, offset_px=2.5):
    """An exact model whose keypoints carry 0.2 px noise, and ``share`` of image 0's observations shifted by
    ``offset_px`` in one direction: under the 4 px filter, so only the loss or a tighter filter can discount them."""
    scene, images, features, model = exact_model(seed=seed, n_cams=6, n_points=300, noise_px=0.2)
    rng = np.random.default_rng(seed)
    on_0 = np.array([int(t[t[:, 0] == 0][0, 1]) for t in model.tracks if (t[:, 0] == 0).any()])
    biased = rng.choice(on_0, int(share * len(on_0)), replace=False)
    features[0].keypoints[biased] += np.array([offset_px, 0.0])
    return scene, images, features, model, biased


def _rotation_error(out, scene):
    R_gt = np.array([p.R for p in scene.cam_from_world])
    return float(np.mean(align_rotations(np.array([out.cam_from_world[k].R for k in sorted(out.cam_from_world)]), R_gt)))


def test_a_tighter_filter_before_the_last_round_drops_the_observations_between_the_two_thresholds():
    scene, images, features, model, biased = _with_biased_observations(offset_px=3.0)  # between 1.5 and 4 px
    loose, _ = bundle_adjust_model(model, images, scene.cameras, features, BundleAdjustConfig(enabled=True, final_max_reproj_error_px=4.0))
    tight, _ = bundle_adjust_model(model, images, scene.cameras, features, BundleAdjustConfig(enabled=True))  # 1.5 px
    assert BundleAdjustConfig().final_max_reproj_error_px == 1.5

    def kept_on_0(m):
        return {int(o[1]) for t in m.tracks for o in t if o[0] == 0}
    assert len(kept_on_0(loose) & set(biased.tolist())) > 0.9 * len(biased)  # 2.5 px passes the 4 px filter
    assert len(kept_on_0(tight) & set(biased.tolist())) < 0.1 * len(biased)
    assert tight.stats["ba_observations_removed"] > loose.stats["ba_observations_removed"]
    assert _rotation_error(tight, scene) < _rotation_error(loose, scene)


def test_a_cauchy_last_round_discounts_what_the_squared_loss_follows():
    scene, images, features, model, _ = _with_biased_observations()
    loose = dict(enabled=True, final_max_reproj_error_px=4.0)  # the biased observations reach the last round
    squared, _ = bundle_adjust_model(model, images, scene.cameras, features, BundleAdjustConfig(**loose))
    cauchy, _ = bundle_adjust_model(model, images, scene.cameras, features, BundleAdjustConfig(**loose, final_loss="cauchy"))
    assert _rotation_error(cauchy, scene) < 0.8 * _rotation_error(squared, scene)


def test_the_last_rounds_settings_are_checked():
    import pytest

    with pytest.raises(ValueError):
        BundleAdjustConfig(final_max_reproj_error_px=0.0)
    with pytest.raises(ValueError):
        BundleAdjustConfig(max_reproj_error_px=-1.0)
