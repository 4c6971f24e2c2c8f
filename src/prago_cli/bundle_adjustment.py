"""Optional final stage (``prago run --bundle-adjust``): pycolmap's bundle adjustment on each model.

Round 1 uses a robust (Cauchy, 1 px) loss so that wrong observations do not drag the poses; the
observations that still reproject worse than ``max_reproj_error_px`` are then removed, and round 2
refines with a plain squared loss. Intrinsics are refined only where prago had to guess them
(``refine_intrinsics="auto"``): user-given or EXIF intrinsics stay fixed, as ``colmap mapper`` users
fixing known cameras expect.

Entry point: :func:`bundle_adjust_model`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prago_cli.io.colmap_model import model_to_reconstruction, reconstruction_to_model, update_camera_specs
from prago_cli.types import CameraSpec, ImageFeatures, ImageInfo, ModelResult


@dataclass(frozen=True)
class BundleAdjustConfig:
    enabled: bool = False  # run pycolmap's bundle adjustment on each model (prago run --bundle-adjust)
    refine_intrinsics: str = "auto"  # auto: refine focal (and k) only where intrinsics were guessed | yes | no
    rounds: int = 2  # per BA: robust BA, filter observations, plain BA
    retriangulation_rounds: int = 1  # re-triangulate all pairs with the adjusted poses, then BA again
    max_reproj_error_px: float = 4.0  # observations above this are removed between rounds
    max_iterations: int = 100


def observation_errors(rec) -> dict[int, np.ndarray]:
    """Reprojection error (pixels) of every observation of every point: point3D id -> (L,) errors."""
    out: dict[int, np.ndarray] = {}
    for pid, p in rec.points3D.items():
        errs = []
        for e in p.track.elements:
            img = rec.image(e.image_id)
            cam = rec.camera(img.camera_id)
            xc = img.cam_from_world() * p.xyz
            if xc[2] <= 1e-9:
                errs.append(np.inf)
                continue
            uv = cam.img_from_cam(np.asarray(xc, dtype=np.float64)[None])[0]
            errs.append(float(np.linalg.norm(uv - img.points2D[e.point2D_idx].xy)))
        out[pid] = np.array(errs)
    return out


def filter_observations(rec, max_error_px: float) -> int:
    """Delete observations above the threshold (and points left with fewer than 2); returns how many went."""
    removed = 0
    for pid, errs in observation_errors(rec).items():
        p = rec.points3D[pid]
        elems = list(p.track.elements)
        bad = [e for e, err in zip(elems, errs) if not err <= max_error_px]
        if len(elems) - len(bad) < 2:
            removed += len(elems)
            rec.delete_point3D(pid)
            continue
        for e in bad:
            rec.delete_observation(e.image_id, e.point2D_idx)
            removed += 1
    return removed


def _options(cfg: BundleAdjustConfig, refine_intrinsics: bool, robust: bool):
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = refine_intrinsics
    opts.refine_extra_params = refine_intrinsics
    opts.refine_principal_point = False
    opts.print_summary = False
    opts.ceres.solver_options.max_num_iterations = int(cfg.max_iterations)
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
    rec = model_to_reconstruction(model, images, cameras, features)
    before = rec.compute_mean_reprojection_error()
    removed = 0
    for r in range(max(1, cfg.rounds)):
        ba_config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            ba_config.add_image(image_id)
        ba_config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)  # 7-dof gauge, as colmap's BA
        adjuster = pycolmap.create_default_bundle_adjuster(_options(cfg, refine, robust=(r == 0 and cfg.rounds > 1)), ba_config, rec)
        adjuster.solve()
        if r < cfg.rounds - 1:
            removed += filter_observations(rec, cfg.max_reproj_error_px)
    removed += filter_observations(rec, cfg.max_reproj_error_px)
    out = reconstruction_to_model(rec, model)
    out.stats.update(
        ba_mean_reprojection_error_before_px=float(before),
        ba_mean_reprojection_error_after_px=float(rec.compute_mean_reprojection_error()),
        ba_observations_removed=int(removed),
        ba_refined_intrinsics=bool(refine),
        num_points3D=int(len(out.points_xyz)),
    )
    return out, update_camera_specs(rec, cameras)
