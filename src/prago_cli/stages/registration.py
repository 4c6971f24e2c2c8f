"""Re-registration by PnP: a camera that the averaging placed wrongly is placed again from the model's points.

Rotation averaging and BATA place a camera from its pairs' relative poses. Where those pairs are few or wrong,
the camera can end tens of degrees off, and bundle adjustment cannot bring it back: its observations reproject
far from its keypoints, the adjustment's filter drops them, and the camera stays where it was (measured on the
bench of issue #20: dino w177, one camera 51.8 deg off after ``--bundle-adjust``). Its keypoints, though, are often
matched to keypoints of other images whose 3D points the model holds. A robust absolute pose (P3P in LO-RANSAC,
then a non-linear refinement: pycolmap's ``estimate_and_refine_absolute_pose``) from those 2D-3D correspondences
pools every pair's matches, so it can succeed where no single pair's essential matrix did.

A camera's pose is replaced only where the new pose explains clearly more correspondences than the current one
(``min_gain`` times as many, and at least ``min_inliers``): a camera that is already right keeps its pose
bit for bit.

Entry point: :func:`reregister_cameras`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.conventions import rigid_from_pycolmap
from prago_cli.stages.bundle_adjustment import reprojection_errors
from prago_cli.types import CameraSpec, ImageFeatures, ModelResult


@dataclass(frozen=True)
class RegistrationConfig:
    enabled: bool = True  # inside --bundle-adjust / --clean-tracks: re-register cameras by PnP on the adjusted points
    max_error_px: float = 4.0  # a 2D-3D correspondence is an inlier of a pose when it reprojects within this
    min_inliers: int = 20  # a new pose needs at least this many inliers (a camera with no right match reached 4-7 on the bench)
    min_gain: float = 1.5  # ... and this many times the inliers of the current pose
    max_trials: int = 10000  # RANSAC's cap


@dataclass
class Registration:
    """What :func:`reregister_cameras` did, per image index of the model."""

    cam_from_world: dict[int, Rigid3]  # every image of the model; replaced poses where ``replaced`` says so
    replaced: list[int] = field(default_factory=list)
    inliers_before: dict[int, int] = field(default_factory=dict)  # at the current pose
    inliers_after: dict[int, int] = field(default_factory=dict)  # at the PnP pose (absent where PnP failed)
    correspondences: dict[int, int] = field(default_factory=dict)


def correspondences_2d3d(model: ModelResult, image: int, features: list[ImageFeatures],
                         matches: dict[tuple[int, int], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences of one image of ``model``: each putative match of ``image`` to a keypoint of another image
    of the model that a track holds gives (that match's keypoint in ``image``, the track's point), where at least two
    images other than ``image`` observe that point.

    Returns (keypoint indices (C,), point indices (C,)), unique pairs, sorted."""
    return _correspondences(_point_of(model, features), np.array([len(t) for t in model.tracks]), image, matches)


def _correspondences(point_of: dict[int, np.ndarray], lengths: np.ndarray, image: int, matches: dict[tuple[int, int], np.ndarray]):
    kp, pt = [], []
    for (a, b), m in matches.items():
        if len(m) == 0 or image not in (a, b):
            continue
        other, col_i, col_j = (b, 0, 1) if a == image else (a, 1, 0)
        if other not in point_of:
            continue
        p = point_of[other][m[:, col_j]]
        sel = p >= 0
        kp.append(m[sel, col_i])
        pt.append(p[sel])
    if not kp:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs = np.unique(np.stack([np.concatenate(kp), np.concatenate(pt)], 1).astype(np.int64), axis=0)
    # only points that at least two other images see: a point of this image and one other (two wrong cameras that
    # agree with each other) would vouch for the pose being tested
    own = point_of[image]
    others = lengths[pairs[:, 1]] - np.isin(pairs[:, 1], own[own >= 0])
    pairs = pairs[others >= 2]
    return pairs[:, 0], pairs[:, 1]


def _point_of(model: ModelResult, features: list[ImageFeatures]) -> dict[int, np.ndarray]:
    """Per image index of the model: (N,) the point index of each keypoint, -1 where no track holds it."""
    point_of = {k: np.full(len(features[k].keypoints), -1, np.int64) for k in model.image_ids}
    if model.tracks:
        obs = np.concatenate(model.tracks)  # (O, 2) image, keypoint
        pt = np.repeat(np.arange(len(model.tracks)), [len(t) for t in model.tracks])
        for k in point_of:
            sel = obs[:, 0] == k
            point_of[k][obs[sel, 1]] = pt[sel]
    return point_of


def _inliers(pose: Rigid3, camera, xy: np.ndarray, xyz: np.ndarray, max_error_px: float) -> int:
    return int(np.sum(reprojection_errors(pose, camera, xyz, xy) <= max_error_px))


def reregister_cameras(
    model: ModelResult,
    cameras: list[CameraSpec],
    features: list[ImageFeatures],
    matches: dict[tuple[int, int], np.ndarray],
    cfg: RegistrationConfig = RegistrationConfig(),
    seed: int = 0,
) -> Registration:
    """Place again, by PnP on the model's own points, each camera whose current pose explains few of its 2D-3D
    correspondences. Pure: the model is not changed; the caller re-triangulates with the returned poses.

    ``matches``: putative matches per pair of global image indices, (M, 2) keypoint indices, as
    :class:`prago_cli.types.Evidence` holds them. Deterministic under ``seed``."""
    import pycolmap

    out = Registration(cam_from_world=dict(model.cam_from_world))
    if not cfg.enabled or len(model.image_ids) < 4 or not model.tracks:
        return out
    point_of = _point_of(model, features)
    lengths = np.array([len(t) for t in model.tracks])
    for k in model.image_ids:
        kp, pt = _correspondences(point_of, lengths, k, matches)
        out.correspondences[k] = int(len(kp))
        if len(kp) < max(4, cfg.min_inliers):
            continue
        xy = features[k].keypoints[kp].astype(np.float64)
        xyz = model.points_xyz[pt].astype(np.float64)
        camera = cameras[k].to_pycolmap()
        before = _inliers(model.cam_from_world[k], camera, xy, xyz, cfg.max_error_px)
        out.inliers_before[k] = before
        if len(kp) < cfg.min_gain * before:  # even all of them would not be enough of a gain
            continue
        opts = pycolmap.AbsolutePoseEstimationOptions()
        opts.ransac.max_error = float(cfg.max_error_px)
        opts.ransac.max_num_trials = int(cfg.max_trials)
        opts.ransac.random_seed = int(seed) + int(k)
        opts.ransac.num_threads = 1
        found = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, camera, opts)
        if found is None:
            continue
        new = rigid_from_pycolmap(found["cam_from_world"])
        after = _inliers(new, camera, xy, xyz, cfg.max_error_px)
        out.inliers_after[k] = after
        if after >= cfg.min_inliers and after >= cfg.min_gain * before:
            out.cam_from_world[k] = new
            out.replaced.append(k)
    return out
