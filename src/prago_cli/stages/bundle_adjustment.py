"""Optional final stage (``prago run --bundle-adjust``): pycolmap's bundle adjustment on each model.

Round 1 uses a robust (Cauchy, 1 px) loss so that wrong observations do not drag the poses; after
it the observations that reproject worse than ``final_max_reproj_error_px`` (1.5 px) are removed, and
round 2 refines with a plain squared loss, after which those worse than ``max_reproj_error_px`` (4 px)
go. Intrinsics are refined only where prago had to guess them (``refine_intrinsics="auto"``): user-given or EXIF intrinsics stay fixed, as ``colmap mapper`` users
fixing known cameras expect.

Entry point: :func:`bundle_adjust_model`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prago_cli.io.colmap_model import model_to_reconstruction, reconstruction_to_model, update_camera_specs
from prago_cli.types import CameraSpec, ImageFeatures, ImageInfo, ModelResult, StrChoice


class IntrinsicsRefinement(StrChoice):
    AUTO = "auto"  # refine focal (and k) only where intrinsics were guessed
    YES = "yes"
    NO = "no"


class LossChoice(StrChoice):
    SQUARED = "squared"
    CAUCHY = "cauchy"  # scale 1 px


@dataclass(frozen=True)
class BundleAdjustConfig:
    enabled: bool = False  # run pycolmap's bundle adjustment on each model (prago run --bundle-adjust)
    refine_intrinsics: IntrinsicsRefinement = IntrinsicsRefinement.AUTO  # auto: refine focal (and k) only where intrinsics were guessed | yes | no
    rounds: int = 2  # solves per pass: robust (Cauchy) first, then final_loss; observations filtered after each
    retriangulation_rounds: int = 1  # re-triangulate all pairs with the adjusted poses, then BA again
    max_reproj_error_px: float = 4.0  # observations above this are removed after each round but the one before the last
    # the last of several rounds: its loss, and the filter before it (the other filters stay at max_reproj_error_px).
    # 1.5 px: the squared loss otherwise follows the residuals between 1 and 4 px that the Cauchy round discounted;
    # on the 8 real_train scenes it took --bundle-adjust's median rotation error down by 7-35 % (templeRing 0.162 ->
    # 0.145 deg, dino 0.230 -> 0.149), and TUM's up by 5 % (docs/benchmarks.md, "A tighter filter before the
    # adjustment's last round"); 4.0 gives the adjustment of before 2026-12-25's thirteenth session
    final_loss: LossChoice = LossChoice.SQUARED  # squared | cauchy (whose optimum colmap bundle_adjuster cannot reach)
    final_max_reproj_error_px: float = 1.5
    # Ceres stops at max_iterations or where a step changes the cost by less than function_tolerance of it. COLMAP's
    # tolerance is 0: on the example 100 iterations crept on with no visible change, while narrow-view graphs (dino)
    # had not converged at 100 (docs/benchmarks.md, "Cameras placed again by PnP inside the bundle adjustment")
    max_iterations: int = 500
    function_tolerance: float = 1e-8
    # without ``enabled``: run the adjustment only to choose the written tracks, and write prago's own poses with
    # them (``prago run --clean-tracks``), so that ``colmap bundle_adjuster`` from the initialisation (run twice) reaches
    # what ``--bundle-adjust`` reaches (a squared loss on tracks a robust first round has not screened ends elsewhere)
    clean_tracks: bool = False

    def __post_init__(self) -> None:
        if self.max_reproj_error_px <= 0 or self.final_max_reproj_error_px <= 0:
            raise ValueError("need max_reproj_error_px > 0 and final_max_reproj_error_px > 0")


def reprojection_errors(cam_from_world, camera, xyz: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(n,) pixel distance between ``xy`` (n, 2) and the projections of ``xyz`` (n, 3) by a pose (:class:`Rigid3`) and a
    ``pycolmap.Camera``; ``inf`` for a point behind the camera."""
    err = np.full(len(xyz), np.inf)
    xc = xyz @ cam_from_world.R.T + cam_from_world.t
    front = xc[:, 2] > 1e-9
    if front.any():
        err[front] = np.linalg.norm(np.asarray(camera.img_from_cam(xc[front])) - xy[front], axis=1)
    return err


def filter_observations(
    model: ModelResult, cameras: list[CameraSpec], features: list[ImageFeatures], max_error_px: float
) -> tuple[ModelResult, int]:
    """Drop observations that reproject worse than ``max_error_px`` or lie behind their camera, and
    points left with fewer than 2. Returns the filtered model and the number of observations removed."""
    if not model.tracks:
        return model, 0
    lengths = np.array([len(t) for t in model.tracks])
    obs = np.concatenate(model.tracks)  # (O, 2) image, keypoint
    pt = np.repeat(np.arange(len(model.tracks)), lengths)
    err = np.full(len(obs), np.inf)
    for k in np.unique(obs[:, 0]):
        sel = np.flatnonzero(obs[:, 0] == k)
        err[sel] = reprojection_errors(model.cam_from_world[int(k)], cameras[int(k)].to_pycolmap(), model.points_xyz[pt[sel]],
                                       features[int(k)].keypoints[obs[sel, 1]])
    good = err <= max_error_px
    keep_pt = np.bincount(pt[good], minlength=len(model.tracks)) >= 2
    bounds = np.r_[0, np.cumsum(lengths)]
    tracks, errs = [], []
    for p in np.flatnonzero(keep_pt):
        m = good[bounds[p] : bounds[p + 1]]
        tracks.append(model.tracks[p][m])
        errs.append(float(err[bounds[p] : bounds[p + 1]][m].mean()))
    xyz, rgb = model.points_xyz[keep_pt], model.points_rgb[keep_pt]
    removed = int(len(obs) - sum(len(t) for t in tracks))
    out = ModelResult(
        image_ids=model.image_ids, cam_from_world=model.cam_from_world, points_xyz=xyz.reshape(-1, 3),
        points_rgb=rgb.astype(np.uint8).reshape(-1, 3), points_error=np.array(errs), tracks=tracks,
        edges=model.edges, stats=dict(model.stats), confidence=dict(model.confidence),
    )
    return out, removed


def _options(cfg: BundleAdjustConfig, refine_intrinsics: bool, robust: bool):
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = refine_intrinsics
    opts.refine_extra_params = refine_intrinsics
    opts.refine_principal_point = False
    opts.print_summary = False
    opts.ceres.solver_options.max_num_iterations = int(cfg.max_iterations)
    opts.ceres.solver_options.function_tolerance = float(cfg.function_tolerance)
    # one solver thread: with several, Ceres sums residual blocks in a varying order and two runs of the same
    # input differed in the last bits (measured: fountain subset g006, poses 4e-16, points3D.bin not equal)
    opts.ceres.solver_options.num_threads = 1
    if robust:
        opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        opts.ceres.loss_function_scale = 1.0
    return opts


def bundle_adjust_model(
    model: ModelResult,
    images: list[ImageInfo],
    cameras: list[CameraSpec],
    features: list[ImageFeatures],
    cfg: BundleAdjustConfig = BundleAdjustConfig(),
) -> tuple[ModelResult, list[CameraSpec]]:
    """Bundle-adjust one model; returns the refined model and the camera list with refined intrinsics."""
    import pycolmap

    if len(model.points_xyz) == 0:
        return model, cameras
    if cfg.refine_intrinsics == "auto":
        refine = any(not cameras[k].known for k in model.image_ids)
    else:
        refine = cfg.refine_intrinsics == "yes"
    before = float(model.points_error.mean()) if len(model.points_error) else 0.0
    removed = 0
    out = model
    rounds = max(1, cfg.rounds)
    for r in range(rounds):
        rec = model_to_reconstruction(out, images, cameras, features)
        ba_config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            ba_config.add_image(image_id)
        ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)  # 7-dof gauge, as colmap's BA
        last = r == rounds - 1
        robust = cfg.final_loss == "cauchy" if last else r == 0
        adjuster = pycolmap.create_default_bundle_adjuster(_options(cfg, refine, robust=robust), ba_config, rec)
        adjuster.solve()
        cameras = update_camera_specs(rec, cameras)
        # before the last round, its own filter (final_max_reproj_error_px); after it, the usual one
        threshold = cfg.final_max_reproj_error_px if r == rounds - 2 else cfg.max_reproj_error_px
        out, n_removed = filter_observations(reconstruction_to_model(rec, out), cameras, features, threshold)
        removed += n_removed
    out.stats.update(
        ba_mean_reprojection_error_before_px=before,
        ba_mean_reprojection_error_after_px=float(out.points_error.mean()) if len(out.points_error) else 0.0,
        ba_observations_removed=int(removed),
        ba_refined_intrinsics=bool(refine),
        num_points3D=int(len(out.points_xyz)),
    )
    return out, cameras
