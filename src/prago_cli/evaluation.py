"""Pose evaluation: predicted ``cam_from_world`` poses against ground truth.

Everything here is pure (no printing); results are JSON-ready dicts (plain floats, ints, strings,
lists, ``None``; never NaN).

Notation and conventions
========================

Poses are ``cam_from_world`` (world-to-camera, OpenCV axes): ``x_cam = R_i x_world + t_i``; the
camera centre is ``c_i = -R_i^T t_i``. ``gt`` and ``pred`` map image names to poses. The evaluated
images are ``image_names`` (the images the run was given; by default all ground-truth images, in
sorted order), ``n_images`` of them. An image of ``image_names`` with a predicted pose is
*registered*, otherwise *unregistered*; unregistered images count as failures in every metric.
Predicted images that have no ground truth are ignored (counted in ``n_pred_not_in_gt``).
``d(A, B) = arccos((trace(A^T B) - 1) / 2)`` is the geodesic angle between rotations, in degrees in
the results. The prediction lives in its own gauge (arbitrary world rotation, translation, scale).

Absolute metrics (after aligning the prediction to the ground truth)
---------------------------------------------------------------------

``rot_err_deg`` (per image)
    The global rotation ``G`` minimising the robust L1 cost ``sum_i d(R_pred_i G, R_gt_i)`` over the
    registered images is the geodesic L1 mean (Weiszfeld on SO(3)) of ``G_i = R_pred_i^T R_gt_i``;
    ``G`` is ``R_predworld_from_gtworld``, so ``G^T`` rotates the predicted world into the GT world.
    The error is ``d(R_pred_i G, R_gt_i)``; unregistered images get 180 degrees.
``rot_mean_deg``, ``rot_median_deg``
    Mean and median of ``rot_err_deg`` over all ``n_images`` images (unregistered ones included).
``gt_extent_m``
    The largest distance between two ground-truth camera centres of ``image_names`` (0 for one image).
``pos_err_m`` (per image)
    The predicted centres are aligned to the GT centres by the similarity ``x -> s R x + t``
    (``s >= 0``, ``R`` a proper rotation) that minimises ``sum_i ||s R c_pred_i + t - c_gt_i||^2``
    over the registered images (Umeyama, reflection-corrected: a mirrored reconstruction cannot be
    aligned to zero error). The error is ``||s R c_pred_i + t - c_gt_i||`` in GT units ("m");
    unregistered images get ``gt_extent_m``. When the alignment is not determined by the centres
    (fewer than 3 registered images, or the registered predicted or GT centres are coincident or
    collinear: second singular value of the centred points below 1e-6 times the first), ``R`` is
    fixed to ``G^T`` from the rotation alignment and only ``s >= 0`` and ``t`` are fitted by least
    squares; when the predicted centres coincide (in particular with a single registered image)
    ``s`` is undetermined and set to 1, so a single registered image has position error 0.
    The alignment used is reported under ``sim3`` (``scale``, ``R``, ``t``, ``method`` one of
    ``"umeyama"``, ``"rotation_fallback"``, ``"none"`` when no image is registered).
``pos_mean_m``, ``pos_median_m``
    Mean and median of ``pos_err_m`` over all ``n_images`` images.

Relative metrics (gauge-free, over all unordered pairs)
-------------------------------------------------------

For each pair ``(i, j)`` of ``image_names`` with ``i`` listed before ``j`` (``n_pairs = n(n-1)/2``),
the relative pose ``cam_j_from_cam_i`` is ``R_ij = R_j R_i^T``, ``t_ij = t_j - R_ij t_i``
(``= R_j (c_i - c_j)``), from the prediction and from the ground truth.

``rel_rot_err_deg``
    ``d(R_ij_pred, R_ij_gt)``.
``rel_trans_err_deg``
    The angle between the directions of ``t_ij_pred`` and ``t_ij_gt`` (in [0, 180]); with
    ``EvalConfig.fold_translation`` it is folded to ``min(e, 180 - e)`` (sign-agnostic). A pair
    whose predicted or GT translation has (near) zero norm (coincident centres, no direction) gets
    180 (never folded).
    A pair with an unregistered image gets 180 for both errors.
``rra`` / ``rta`` (``{threshold: fraction}``)
    RRA@tau / RTA@tau: the fraction of pairs with ``rel_rot_err_deg < tau`` / ``rel_trans_err_deg < tau``.
``auc_max`` (``{threshold: value}``)
    AUC@tau of ``e_ij = max(rel_rot_err_deg, rel_trans_err_deg)`` in the SuperGlue / IMC style
    (:func:`pose_auc`): the recall curve ``(e_(k), k / n_pairs)`` of the sorted errors, with
    ``(0, 0)`` prepended, is cut at ``tau`` (kept flat from the last error below ``tau`` to
    ``tau``), integrated over ``[0, tau]`` with the trapezoid rule and divided by ``tau``, so it is in
    [0, 1] and 1 only if all errors are 0.
Relative metrics are ``None`` when there is no pair (a single image).

Summary over many runs (:func:`summarize`)
------------------------------------------

Each run (graph) contributes its ``rot_mean_deg`` and ``pos_mean_m``: ``rot_median_graph_mean_deg`` /
``rot_mean_graph_mean_deg`` are their median / mean over graphs (``pos_*`` likewise),
``rot_pct_below[tau]`` is the percentage (0-100) of graphs with ``rot_mean_deg < tau``
(``pos_pct_below`` likewise) and ``registration_rate`` the fraction of graphs with every image
registered (``n_registered == n_images``).

Per-camera confidence (:func:`with_confidences`, :func:`auroc`, :func:`calibration`)
-------------------------------------------------------------------------------------

When the run's ``prago_run.json`` holds ``images.<name>.confidence`` (the predicted probability that the
image's rotation error is under 5 degrees), each registered image's ``per_image`` entry gets its
``confidence`` and the result a ``confidence`` object over the registered images that have one
(``n_images`` of them; ``n_correct`` with ``rot_err_deg < threshold_deg``, 5):

``auroc``
    The area under the ROC curve of the confidence as a score for the event ``rot_err_deg < 5``: the
    Mann-Whitney statistic ``(sum of the positives' ranks - P (P + 1) / 2) / (P N)`` with tied scores given
    their average rank, i.e. the probability that a random correct image scores above a random wrong one
    (ties count one half). ``None`` when only one class is present.
``ece``, ``bins``
    Expected calibration error over 10 equal-width bins of ``[0, 1]`` (bin ``k`` holds ``k/10 <= c <
    (k+1)/10``, the last also ``c = 1``): ``sum_k (n_k / n) |freq_k - conf_k|`` with ``conf_k`` the bin's
    mean confidence and ``freq_k`` its observed frequency of the event; ``bins`` lists ``lo``, ``hi``,
    ``count``, ``mean_confidence`` and ``frequency`` (``None`` for an empty bin). ``None`` for no image.
``mean_confidence``, ``accuracy``
    The mean confidence and the observed frequency of the event over the ``n_images`` images.
:func:`summarize` pools the images of every run that has confidences into one such object.

Threshold keys are strings made by :func:`format_threshold` (``5.0 -> "5"``, ``0.05 -> "0.05"``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from prago_cli.errors import InputError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.untrusted import first_line, input_error, show_str
from prago_cli.geometry.rotations import angle_between, geodesic_l1_mean

__all__ = [
    "CONFIDENCE_THRESHOLD_DEG",
    "EvalConfig",
    "auroc",
    "calibration",
    "confidence_metrics",
    "evaluate",
    "evaluate_model_dir",
    "find_models",
    "format_threshold",
    "is_model_dir",
    "load_poses",
    "pose_auc",
    "summarize",
    "umeyama_sim3",
    "with_confidences",
]

CONFIDENCE_THRESHOLD_DEG = 5.0  # the event a run's confidence predicts: rotation error below this
CONFIDENCE_DEFINITION = (
    "Over the registered images with a confidence in prago_run.json (the predicted probability that "
    "rot_err_deg < threshold_deg): auroc, the Mann-Whitney AUROC of the confidence for that event (ties: "
    "average ranks; None with one class only); ece, the expected calibration error over 10 equal-width bins; "
    "bins, per bin the count, mean confidence and observed frequency."
)
UNREGISTERED_ROT_ERR_DEG = 180.0
DEGENERATE_TRANS_ERR_DEG = 180.0
_COLLINEAR_RTOL = 1e-6  # second / first singular value of centred points below this: collinear
_COINCIDENT_RTOL = 1e-9  # first singular value below this times the coordinate magnitude: coincident
_ZERO_TRANSLATION_RTOL = 1e-9  # relative-translation norm below this times the largest one: no direction


@dataclass(frozen=True)
class EvalConfig:
    """Thresholds (degrees) of the relative metrics and the translation-angle folding."""

    rra_thresholds_deg: tuple[float, ...] = (5.0, 10.0, 15.0, 30.0)
    rta_thresholds_deg: tuple[float, ...] = (5.0, 10.0, 15.0, 30.0)
    auc_thresholds_deg: tuple[float, ...] = (5.0, 10.0, 20.0)
    fold_translation: bool = False


def format_threshold(x: float) -> str:
    """Threshold -> dict key without trailing zeros: ``5.0 -> "5"``, ``0.05 -> "0.05"``."""
    return np.format_float_positional(float(x), trim="-")


def _definitions(fold_translation: bool) -> dict[str, str]:
    fold = (
        "folded to min(e, 180 - e)" if fold_translation else "not folded (0-180)"
    )
    return {
        "n_images": "Number of evaluated images (the images the run was given).",
        "n_registered": "Number of evaluated images that have a predicted pose; the others count as failures.",
        "n_pred_not_in_gt": "Number of predicted images without ground truth (ignored).",
        "rot_err_deg": (
            "Per image, geodesic angle d(R_pred G, R_gt) after the global rotation G minimising "
            "sum_i d(R_pred_i G, R_gt_i) over registered images (Weiszfeld L1 mean); 180 if unregistered."
        ),
        "rot_mean_deg": "Mean of rot_err_deg over all n_images images.",
        "rot_median_deg": "Median of rot_err_deg over all n_images images.",
        "gt_extent_m": "Largest distance between two ground-truth camera centres of the evaluated images.",
        "pos_err_m": (
            "Per image, distance ||s R c_pred + t - c_gt|| after a positive-scale, reflection-free Sim(3) "
            "least-squares alignment of registered camera centres (Umeyama; rotation fixed to the rotation "
            "alignment if fewer than 3 or collinear centres); gt_extent_m if unregistered."
        ),
        "pos_mean_m": "Mean of pos_err_m over all n_images images, in ground-truth units.",
        "pos_median_m": "Median of pos_err_m over all n_images images, in ground-truth units.",
        "sim3": "The alignment x -> scale R x + t from the predicted world to the ground-truth world used for pos_err_m.",
        "rel_rot_err_deg": (
            "Per pair (i, j), geodesic angle between predicted and GT cam_j_from_cam_i rotations; "
            "180 if either image is unregistered."
        ),
        "rel_trans_err_deg": (
            f"Per pair (i, j), angle between predicted and GT cam_j_from_cam_i translation directions, {fold}; "
            "180 if either image is unregistered or a translation has zero norm."
        ),
        "rra": "RRA@tau: fraction of all image pairs with rel_rot_err_deg < tau.",
        "rta": "RTA@tau: fraction of all image pairs with rel_trans_err_deg < tau.",
        "auc_max": (
            "AUC@tau: area under the recall curve of max(rel_rot_err_deg, rel_trans_err_deg) over all pairs "
            "on [0, tau] (trapezoid rule, (0, 0) prepended), divided by tau."
        ),
    }


SUMMARY_DEFINITIONS: dict[str, str] = {
    "n_graphs": "Number of evaluated runs (graphs).",
    "rot_median_graph_mean_deg": "Median over graphs of each graph's rot_mean_deg.",
    "rot_mean_graph_mean_deg": "Mean over graphs of each graph's rot_mean_deg.",
    "pos_median_graph_mean_m": "Median over graphs of each graph's pos_mean_m.",
    "pos_mean_graph_mean_m": "Mean over graphs of each graph's pos_mean_m.",
    "rot_pct_below": "Percentage (0-100) of graphs whose rot_mean_deg is below each threshold (degrees).",
    "pos_pct_below": "Percentage (0-100) of graphs whose pos_mean_m is below each threshold (GT units).",
    "registration_rate": "Fraction of graphs in which every image was registered (n_registered == n_images).",
}


# --------------------------------------------------------------------------------------------- I/O


def is_model_dir(path: Path) -> bool:
    """Whether ``path`` is a folder with COLMAP ``cameras`` and ``images`` files (text or binary)."""
    path = Path(path)
    has = lambda stem: (path / f"{stem}.txt").is_file() or (path / f"{stem}.bin").is_file()  # noqa: E731
    return path.is_dir() and has("cameras") and has("images")


def load_poses(path: Path) -> dict[str, Rigid3]:
    """Image name -> ``cam_from_world`` of the registered images of a COLMAP model folder."""
    import pycolmap

    from prago_cli.io.conventions import rigid_from_pycolmap

    path = Path(path)
    if not path.is_dir():
        raise InputError("COLMAP model folder not found", path=path)
    if not is_model_dir(path):
        raise InputError("not a COLMAP model (no cameras/images .txt or .bin files)", path=path)
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises ValueError/RuntimeError with a C++ message (several lines)
        raise input_error(f"cannot read COLMAP model: {first_line(str(err)) or type(err).__name__}", path=path) from err
    poses: dict[str, Rigid3] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        try:
            name = image.name
        except UnicodeDecodeError as err:  # pycolmap hands names over as UTF-8
            raise InputError(f"image {image.image_id}: its name is not UTF-8 text (invalid byte at offset {err.start})",
                             path=path) from None
        if name in poses:
            raise input_error(f"image name {show_str(name)} appears twice in the model", path=path)
        poses[name] = rigid_from_pycolmap(image.cam_from_world())
    return poses


def find_models(path: Path) -> list[Path]:
    """``[path]`` if it is a model folder, else its numbered model sub-folders (``0, 1, ...``, numeric order)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError("model folder not found", path=path)
    if is_model_dir(path):
        return [path]
    subs = [p for p in path.iterdir() if p.name.isdigit() and is_model_dir(p)]
    if not subs:
        raise InputError("no COLMAP model here nor in numbered sub-folders (0, 1, ...)", path=path)
    return sorted(subs, key=lambda p: int(p.name))


# ------------------------------------------------------------------------------------- alignment


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s R src + t`` with ``s >= 0`` and ``det R = +1`` (Umeyama 1991).

    ``src``, ``dst``: (n, 3) corresponding points. The reflection correction keeps ``R`` proper, so a
    mirrored point set is not fitted exactly. Raises ``ValueError`` if the shapes differ or ``src`` has
    no spread (the scale is then undefined).

    Kept by hand rather than ``pycolmap.estimate_sim3d`` (``bench/bench_vs_pycolmap.py``, rows "Sim(3)
    alignment"): the two agree to 3e-14 on random point sets, but pycolmap 4.2.1 returns no transform for
    exactly coplanar sets (a planar camera path, the evaluation tests' constructed case), which this fits.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) == 0:
        raise ValueError(f"umeyama_sim3 needs two (n, 3) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs**2).sum()) / len(src)
    if var_s <= 0.0:
        raise ValueError("umeyama_sim3: source points coincide, the scale is undefined")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    S[2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    R = (U * S) @ Vt
    s = float(D @ S) / var_s
    t = mu_d - s * R @ mu_s
    return s, R, t


def _point_rank(X: np.ndarray) -> int:
    """0 if the points (n, 3) coincide, 1 if collinear, 2 or 3 otherwise (relative tolerances)."""
    if len(X) < 2:
        return 0
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    if sv[0] <= _COINCIDENT_RTOL * max(float(np.abs(X).max()), 1e-300):
        return 0
    return 1 + int(np.sum(sv[1:] > _COLLINEAR_RTOL * sv[0]))


def _scale_translation_fit(p: np.ndarray, g: np.ndarray) -> tuple[float, np.ndarray]:
    """Least squares ``g ≈ s p + t`` with ``s >= 0`` (``s = 1`` when the points ``p`` coincide)."""
    pc, gc = p - p.mean(0), g - g.mean(0)
    if _point_rank(p) == 0:
        s = 1.0
    else:
        s = max(float((pc * gc).sum()) / float((pc**2).sum()), 0.0)
    return s, g.mean(0) - s * p.mean(0)


def _stack(poses: Iterable[Rigid3]) -> tuple[np.ndarray, np.ndarray]:
    poses = list(poses)
    if not poses:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack([np.asarray(p.R, float) for p in poses]), np.stack([np.asarray(p.t, float) for p in poses])


def _centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -np.einsum("nji,nj->ni", R, t)  # -R^T t


# ------------------------------------------------------------------------------------- metrics


def pose_auc(errors: Sequence[float], thresholds: Sequence[float]) -> dict[str, float | None]:
    """AUC@tau of the recall curve of ``errors`` (SuperGlue/IMC style), keyed by :func:`format_threshold`.

    The sorted errors ``e_(1) <= ... <= e_(n)`` give recall points ``(e_(k), k / n)``; ``(0, 0)`` is
    prepended, the points with ``e_(k) < tau`` are kept and the curve is continued flat to ``tau``; the
    trapezoid-rule area over ``[0, tau]`` divided by ``tau`` is returned. ``None`` for no errors.
    """
    e = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    out: dict[str, float | None] = {}
    for tau in thresholds:
        if tau <= 0:
            raise ValueError(f"AUC thresholds must be positive, got {tau}")
        if len(e) == 0:
            out[format_threshold(tau)] = None
            continue
        k = int(np.searchsorted(e, tau, side="left"))  # errors e[:k] are below tau
        x = np.concatenate([[0.0], e[:k], [tau]])
        recall = np.concatenate([[0.0], np.arange(1, k + 1) / len(e)])
        y = np.concatenate([recall, recall[-1:]])
        area = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))
        out[format_threshold(tau)] = area / float(tau)
    return out


def _rotation_alignment(Rp: np.ndarray, Rg: np.ndarray) -> np.ndarray:
    """``G = R_predworld_from_gtworld``: the L1 geodesic mean of ``R_pred_i^T R_gt_i``."""
    if len(Rp) == 0:
        return np.eye(3)
    return geodesic_l1_mean(np.swapaxes(Rp, -1, -2) @ Rg)


def _relative_errors(
    Rp: np.ndarray, tp: np.ndarray, Rg: np.ndarray, tg: np.ndarray, reg: np.ndarray, fold: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Relative rotation and translation-direction errors (degrees) of all pairs ``i < j``."""
    i, j = np.triu_indices(len(Rg), k=1)

    def rel(R, t):
        R_ij = R[j] @ np.swapaxes(R[i], -1, -2)
        return R_ij, t[j] - np.einsum("nab,nb->na", R_ij, t[i])

    Rp_ij, tp_ij = rel(Rp, tp)
    Rg_ij, tg_ij = rel(Rg, tg)
    rot = np.degrees(angle_between(Rp_ij, Rg_ij))
    n_p, n_g = np.linalg.norm(tp_ij, axis=-1), np.linalg.norm(tg_ij, axis=-1)
    both = reg[i] & reg[j]
    ok_p = n_p > _ZERO_TRANSLATION_RTOL * (n_p[both].max() if both.any() else 0.0) + 1e-300
    ok_g = n_g > _ZERO_TRANSLATION_RTOL * (n_g.max() if len(n_g) else 0.0) + 1e-300
    ok = ok_p & ok_g
    cos = np.einsum("na,na->n", tp_ij, tg_ij) / np.where(ok, n_p * n_g, 1.0)
    trans = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    if fold:
        trans = np.minimum(trans, 180.0 - trans)
    trans = np.where(ok, trans, DEGENERATE_TRANS_ERR_DEG)
    rot = np.where(both, rot, UNREGISTERED_ROT_ERR_DEG)
    trans = np.where(both, trans, UNREGISTERED_ROT_ERR_DEG)
    return rot, trans


def _fractions_below(errors: np.ndarray, thresholds: Sequence[float]) -> dict[str, float | None]:
    if len(errors) == 0:
        return {format_threshold(t): None for t in thresholds}
    return {format_threshold(t): float(np.mean(errors < t)) for t in thresholds}


def _stat(x: np.ndarray, fn) -> float | None:
    return float(fn(x)) if len(x) else None


def evaluate(
    gt: dict[str, Rigid3],
    pred: dict[str, Rigid3],
    image_names: list[str] | None = None,
    cfg: EvalConfig = EvalConfig(),
) -> dict:
    """Absolute and relative pose errors of ``pred`` against ``gt`` (see the module docstring).

    ``image_names``: the images the run was given (default: all of ``gt``, sorted); each must have
    ground truth. Images missing from ``pred`` are unregistered failures. Returns a JSON-ready dict.
    """
    names = list(dict.fromkeys(sorted(gt) if image_names is None else image_names))
    if not names:
        raise InputError("no images to evaluate")
    _check_ground_truth_covers(gt, names, None)
    n = len(names)
    reg = np.array([name in pred for name in names], dtype=bool)
    reg_idx = np.flatnonzero(reg)

    Rg, tg = _stack(gt[name] for name in names)
    cg = _centres(Rg, tg)
    # Unregistered images get placeholder identity poses; every metric masks them out.
    Rp, tp = np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))
    if len(reg_idx):
        Rp[reg_idx], tp[reg_idx] = _stack(pred[names[k]] for k in reg_idx)
    cp = _centres(Rp, tp)

    # Rotation: robust global rotation, then per-image geodesic error.
    G = _rotation_alignment(Rp[reg], Rg[reg])
    rot_err = np.full(n, UNREGISTERED_ROT_ERR_DEG)
    rot_err[reg] = np.degrees(angle_between(Rp[reg] @ G, Rg[reg]))

    # Position: Sim(3) of the camera centres.
    pos_err, gt_extent, (s, R_a, t_a, method) = _position_errors(cp, cg, reg, G)

    # Relative metrics over all pairs.
    rel_rot, rel_trans = _relative_errors(Rp, tp, Rg, tg, reg, cfg.fold_translation)

    return _report(names, pred, gt, reg, rot_err, pos_err, gt_extent, rel_rot, rel_trans, (s, R_a, t_a, method), G, cfg)


def _check_ground_truth_covers(gt: dict[str, Rigid3], names: list[str], gt_path: Path | None) -> None:
    """InputError (naming the ground-truth model when known) if an evaluated image has no ground-truth pose."""
    missing = [n for n in names if n not in gt]
    if not missing:
        return
    shown = ", ".join(show_str(n) for n in missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
    where = "in this ground-truth model" if gt_path is not None else "(no entry in the ground truth)"
    raise input_error(
        f"{len(missing)} of the {len(names)} evaluated images have no ground-truth pose {where}: {shown}",
        path=gt_path,
    )


def _position_errors(cp: np.ndarray, cg: np.ndarray, reg: np.ndarray, G: np.ndarray):
    """Per-image camera-centre errors after a Sim(3) of the registered centres onto the ground truth (the
    rotation-only fit :func:`_scale_translation_fit` under 3 images or with collinear centres); unregistered
    images get the ground truth's extent. Returns (errors, extent, (s, R, t, method))."""
    n = len(cg)
    gt_extent = 0.0
    if n > 1:
        from scipy.spatial.distance import pdist

        gt_extent = float(pdist(cg).max())
    k = int(reg.sum())
    if k == 0:
        s, R_a, t_a, method = 1.0, np.eye(3), np.zeros(3), "none"
    elif k >= 3 and _point_rank(cp[reg]) >= 2 and _point_rank(cg[reg]) >= 2:
        s, R_a, t_a = umeyama_sim3(cp[reg], cg[reg])
        method = "umeyama"
    else:
        R_a = G.T  # gtworld_from_predworld
        s, t_a = _scale_translation_fit(cp[reg] @ R_a.T, cg[reg])
        method = "rotation_fallback"
    pos_err = np.full(n, gt_extent)
    pos_err[reg] = np.linalg.norm(s * cp[reg] @ R_a.T + t_a - cg[reg], axis=-1)
    return pos_err, gt_extent, (s, R_a, t_a, method)


def _report(names, pred, gt, reg, rot_err, pos_err, gt_extent, rel_rot, rel_trans, sim3, G, cfg: EvalConfig) -> dict:
    """The JSON-ready result of :func:`evaluate`."""
    s, R_a, t_a, method = sim3
    n = len(names)
    rel_max = np.maximum(rel_rot, rel_trans)
    return {
        "n_images": n,
        "n_registered": int(reg.sum()),
        "n_pred_not_in_gt": sum(1 for name in pred if name not in gt),
        "rot_mean_deg": float(rot_err.mean()),
        "rot_median_deg": float(np.median(rot_err)),
        "pos_mean_m": float(pos_err.mean()),
        "pos_median_m": float(np.median(pos_err)),
        "gt_extent_m": gt_extent,
        "n_pairs": int(len(rel_rot)),
        "rel_rot_mean_deg": _stat(rel_rot, np.mean),
        "rel_rot_median_deg": _stat(rel_rot, np.median),
        "rel_trans_mean_deg": _stat(rel_trans, np.mean),
        "rel_trans_median_deg": _stat(rel_trans, np.median),
        "rra": _fractions_below(rel_rot, cfg.rra_thresholds_deg),
        "rta": _fractions_below(rel_trans, cfg.rta_thresholds_deg),
        "auc_max": pose_auc(rel_max, cfg.auc_thresholds_deg),
        "sim3": {"scale": float(s), "R": R_a.tolist(), "t": [float(v) for v in t_a], "method": method},
        "rot_alignment_R": G.T.tolist(),
        "per_image": {
            name: {
                "registered": bool(reg[k]),
                "rot_err_deg": float(rot_err[k]),
                "pos_err_m": float(pos_err[k]),
            }
            for k, name in enumerate(names)
        },
        "config": {key: (list(v) if isinstance(v, tuple) else v) for key, v in asdict(cfg).items()},
        "definitions": _definitions(cfg.fold_translation),
    }


def evaluate_model_dir(
    gt_path: Path,
    pred_path: Path,
    image_names: list[str] | None = None,
    cfg: EvalConfig = EvalConfig(),
) -> dict:
    """Evaluate every sub-model of ``pred_path`` against the GT model at ``gt_path``.

    ``"models"`` lists each sub-model's metrics (with ``"path"``; without ``"definitions"``). The top
    level holds the metrics of the largest sub-model (most registered images, the first on ties), in
    which the images of the other sub-models count as unregistered (they live in another gauge), plus
    ``"path"``, ``"best_model"`` (its index in ``"models"``), ``"n_models"`` and
    ``"n_registered_any_model"`` (evaluated images registered in at least one sub-model).
    """
    gt = load_poses(Path(gt_path))
    names = list(dict.fromkeys(sorted(gt) if image_names is None else image_names))
    if not names:
        if image_names is None:
            raise InputError("the ground-truth model has no image with a pose", path=gt_path)
        raise InputError("no images to evaluate (the list of evaluated images is empty)", path=pred_path)
    _check_ground_truth_covers(gt, names, Path(gt_path))
    models: list[dict] = []
    registered_any: set[str] = set()
    for model_path in find_models(Path(pred_path)):
        pred = load_poses(model_path)
        registered_any.update(name for name in names if name in pred)
        res = evaluate(gt, pred, names, cfg)
        res["path"] = str(model_path)
        models.append(res)
    best = max(range(len(models)), key=lambda k: (models[k]["n_registered"], -k))
    out = dict(models[best])
    for res in models:
        res.pop("definitions", None)
    out.update(
        best_model=best,
        n_models=len(models),
        n_registered_any_model=len(registered_any),
        models=models,
    )
    return out


# ------------------------------------------------------------------------------------- confidence


def _scores_labels(scores: Sequence[float], labels: Sequence[bool]) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel()
    if len(s) != len(y):
        raise ValueError(f"{len(s)} scores but {len(y)} labels")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores must be finite")
    return s, y.astype(bool)


def auroc(scores: Sequence[float], labels: Sequence[bool]) -> float | None:
    """Area under the ROC curve of ``scores`` for the positive ``labels``: the Mann-Whitney U statistic over
    ``P * N`` (tied scores get their average rank, so a tie between a positive and a negative counts 1/2).
    ``None`` when all labels are the same (or there are none)."""
    s, y = _scores_labels(scores, labels)
    n_pos = int(y.sum())
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return None
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    last = np.cumsum(counts)  # 1-based rank of each distinct score's last occurrence
    ranks = (last - (counts - 1) / 2.0)[inverse]  # average rank of each tie group
    u = float(ranks[y].sum()) - n_pos * (n_pos + 1) / 2.0
    return u / (n_pos * n_neg)


def calibration(scores: Sequence[float], labels: Sequence[bool], bins: int = 10) -> dict:
    """Reliability of probabilities ``scores`` (in [0, 1]) for the events ``labels``, over ``bins`` equal-width
    bins (bin ``k``: ``k / bins <= s < (k + 1) / bins``; the last also holds ``s = 1``).

    Returns ``{"n", "ece", "bins": [{"lo", "hi", "count", "mean_confidence", "frequency"}]}``; ``ece`` is
    ``sum_k (count_k / n) |frequency_k - mean_confidence_k|`` (``None`` when ``n = 0``), and an empty bin's
    mean and frequency are ``None``.
    """
    if bins < 1:
        raise ValueError(f"bins must be positive, got {bins}")
    s, y = _scores_labels(scores, labels)
    if np.any((s < 0.0) | (s > 1.0)):
        raise ValueError("scores must be probabilities in [0, 1]")
    k = np.clip(np.floor(s * bins).astype(np.int64), 0, bins - 1)
    out_bins = []
    ece = 0.0
    for b in range(bins):
        sel = k == b
        count = int(sel.sum())
        conf = float(s[sel].mean()) if count else None
        freq = float(y[sel].mean()) if count else None
        if count:
            ece += count / len(s) * abs(freq - conf)
        out_bins.append({"lo": b / bins, "hi": (b + 1) / bins, "count": count, "mean_confidence": conf, "frequency": freq})
    return {"n": int(len(s)), "ece": float(ece) if len(s) else None, "bins": out_bins}


def confidence_metrics(confidences: Sequence[float], rot_err_deg: Sequence[float],
                       threshold_deg: float = CONFIDENCE_THRESHOLD_DEG, bins: int = 10) -> dict:
    """The ``confidence`` object (see the module docstring) of per-image confidences and rotation errors."""
    c = np.asarray(confidences, dtype=np.float64).ravel()
    ok = np.asarray(rot_err_deg, dtype=np.float64).ravel() < threshold_deg
    cal = calibration(c, ok, bins)
    return {
        "threshold_deg": float(threshold_deg),
        "n_images": int(len(c)),
        "n_correct": int(ok.sum()),
        "auroc": auroc(c, ok),
        "ece": cal["ece"],
        "mean_confidence": _stat(c, np.mean),
        "accuracy": _stat(ok.astype(np.float64), np.mean),
        "bins": cal["bins"],
    }


def _confidence_pairs(result: dict) -> tuple[list[float], list[float]]:
    """(confidences, rotation errors) of the registered images of an evaluation that carry a confidence."""
    conf, err = [], []
    for entry in result.get("per_image", {}).values():
        if entry.get("registered") and entry.get("confidence") is not None:
            conf.append(float(entry["confidence"]))
            err.append(float(entry["rot_err_deg"]))
    return conf, err


def with_confidences(result: dict, confidences: dict[str, float]) -> dict:
    """``result`` (of :func:`evaluate` or :func:`evaluate_model_dir`) with each registered image's
    ``confidence`` in ``per_image`` and the ``confidence`` object (also in each of ``models``); ``result``
    itself unchanged when ``confidences`` is empty (a run from before confidences)."""
    if not confidences:
        return result
    out = dict(result)
    out["per_image"] = {
        name: ({**entry, "confidence": float(confidences[name])} if entry.get("registered") and name in confidences else dict(entry))
        for name, entry in result["per_image"].items()
    }
    out["confidence"] = confidence_metrics(*_confidence_pairs(out))
    if "models" in result:
        out["models"] = [with_confidences(m, confidences) for m in result["models"]]
    if "definitions" in result:
        out["definitions"] = {**result["definitions"], "confidence": CONFIDENCE_DEFINITION}
    return out


def summarize(
    results: list[dict],
    rot_thresholds: Sequence[float] = (3, 5, 10, 30, 45),
    pos_thresholds: Sequence[float] = (0.05, 0.1, 0.25, 0.5, 0.75),
) -> dict:
    """Statistics over many runs, one :func:`evaluate` result per graph (see the module docstring)."""
    rot = np.array([r["rot_mean_deg"] for r in results], dtype=np.float64)
    pos = np.array([r["pos_mean_m"] for r in results], dtype=np.float64)
    full = np.array([r["n_registered"] == r["n_images"] for r in results], dtype=bool)
    pct = lambda x, t: float(100.0 * np.mean(x < t)) if len(x) else None  # noqa: E731
    out = {
        "n_graphs": len(results),
        "rot_median_graph_mean_deg": _stat(rot, np.median),
        "rot_mean_graph_mean_deg": _stat(rot, np.mean),
        "pos_median_graph_mean_m": _stat(pos, np.median),
        "pos_mean_graph_mean_m": _stat(pos, np.mean),
        "rot_pct_below": {format_threshold(t): pct(rot, t) for t in rot_thresholds},
        "pos_pct_below": {format_threshold(t): pct(pos, t) for t in pos_thresholds},
        "registration_rate": _stat(full, np.mean),
        "definitions": dict(SUMMARY_DEFINITIONS),
    }
    with_conf = [r for r in results if "confidence" in r]
    if with_conf:  # the registered images of every run with confidences, pooled
        conf, err = [], []
        for r in with_conf:
            c, e = _confidence_pairs(r)
            conf += c
            err += e
        out["confidence"] = {"n_graphs": len(with_conf), **confidence_metrics(conf, err)}
        out["definitions"]["confidence"] = "Pooled over the graphs with confidences: " + CONFIDENCE_DEFINITION
    return out
