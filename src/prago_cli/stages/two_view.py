"""Stage 3: two-view geometry with the calibrated 5-point solver.

Keypoints are first mapped to normalised camera coordinates through each image's COLMAP camera model
(which removes lens distortion), then OpenCV's ``findEssentialMat`` runs a USAC estimator
(MAGSAC++ by default; ``cv2.UsacParams`` with an explicit random state, so every pair is
deterministic under ``--seed``) and ``recoverPose`` picks the decomposition with the most points in
front of both cameras. The result is ``cam2_from_cam1`` (camera i -> camera j, unit translation),
the essential matrix, the inlier matches that pass the cheirality check, and their support.

Entry points: :func:`estimate_pair` (one pair) and :func:`estimate_all_pairs`.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Callable

import cv2
import numpy as np

from prago_cli.stages.box_association import BoxAssociationConfig, associate_boxes, matches_in_box_pairs
from prago_cli.geometry.midpoint import midpoint_depths, midpoints
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import cross3
from prago_cli.types import BoxMatches, CameraSpec, ImageBoxes, ImageFeatures, PairGeometry, StrChoice

Progress = Callable[[str, int, int], None]

# USAC's inner settings (the values every measurement of this module was made with)
LOCAL_OPTIM_ITERATIONS = 10
LOCAL_OPTIM_SAMPLE_SIZE = {"magsac": 28}  # others: LOCAL_OPTIM_SAMPLE_SIZE_DEFAULT
LOCAL_OPTIM_SAMPLE_SIZE_DEFAULT = 50
POLISHER_ITERATIONS = 10
# A pair's translation direction re-estimated with its rotation fixed (:func:`translation_given_rotation`)
# uses a looser threshold than the 5-point solver: the rotation comes from averaging, not from this pair.
DIRECTION_THRESHOLD_FACTOR = 2.0

_METHODS = {
    # name: (score, local optimisation, final polisher)
    "magsac": ("SCORE_METHOD_MAGSAC", "LOCAL_OPTIM_SIGMA", "MAGSAC"),
    "accurate": ("SCORE_METHOD_MSAC", "LOCAL_OPTIM_GC", "LSQ_POLISHER"),
    "msac": ("SCORE_METHOD_MSAC", "LOCAL_OPTIM_INNER_LO", "LSQ_POLISHER"),
}


class UsacMethod(StrChoice):
    MAGSAC = "magsac"
    ACCURATE = "accurate"
    MSAC = "msac"


class KeypointSelection(StrChoice):
    ALL = "all"
    IN_BOXES = "in_boxes"


@dataclass(frozen=True)
class TwoViewConfig:
    method: UsacMethod = UsacMethod.MAGSAC  # USAC variant: magsac | accurate | msac
    threshold_px: float = 1.0  # inlier threshold in pixels (converted with each pair's mean focal length)
    confidence: float = 0.9999
    max_iters: int = 10000
    # The probe: a pair first gets the iterations that would find ``min_inliers`` true inliers among its matches
    # with probability ``probe_confidence`` (:func:`probe_iterations`, the same seed). A pair whose probe finds
    # fewer than ``probe_min_inliers`` keeps the probe's answer (``PairGeometry.probe_only``; it stays below
    # ``min_inliers``); every other pair gets the full ``max_iters`` run, whose answer is the unprobed one. Pairs of
    # unrelated views, whose few chance matches never let USAC stop early, were 155 of the 384 estimated pairs of
    # bench_speed's 30 images and 94 % of its two-view time. :func:`prago_cli.pipeline._settle_probed_pairs` gives
    # the full run to the probed pairs that the view graph's weak tiers could use. 0 turns the probe off.
    probe_confidence: float = 0.99
    probe_min_inliers: int = 10
    # the probe runs on runs of this many images or more (pipeline): below, every pair gets the full run. On 8 images
    # it saved nothing (TUM subsets' two-view time 10.1 s in all, against 10.6 s with it) yet changed 237 of 1,600
    # real_train 8-image graphs (its lost weak pairs inside parts; 8380 -> 8413 cameras under 5 deg)
    probe_min_images: int = 16
    min_matches: int = 15  # pairs with fewer putative matches are not estimated
    min_inliers: int = 15  # an estimated pair needs this many cheirality inliers to become an edge
    # "all": every putative match (the default: on the TUM subsets, 4 RANSAC seeds, the median per-subset
    # error 0.63-0.79 deg against 0.80-1.14 and as many or more subsets under 5 deg; fountain 0.044 against
    # 0.034) | "in_boxes": matches inside matched boxes only (the paper's input)
    keypoints: KeypointSelection = KeypointSelection.ALL

    def __post_init__(self) -> None:
        if not (self.threshold_px > 0 and 0.0 < self.confidence < 1.0 and self.max_iters >= 1):
            raise ValueError("need threshold_px > 0, 0 < confidence < 1 and max_iters >= 1")
        if min(self.min_matches, self.min_inliers, self.probe_min_inliers, self.probe_min_images) < 0:
            raise ValueError("need min_matches, min_inliers, probe_min_inliers, probe_min_images >= 0")
        if not 0.0 <= self.probe_confidence < 1.0:
            raise ValueError("need 0 <= probe_confidence < 1 (0: no probe)")


def normalise_keypoints(camera: CameraSpec, keypoints: np.ndarray) -> np.ndarray:
    """(N, 2) prago pixels -> (N, 2) normalised, undistorted camera coordinates (z = 1 plane)."""
    if len(keypoints) == 0:
        return np.zeros((0, 2))
    return np.asarray(camera.to_pycolmap().cam_from_img(np.asarray(keypoints, dtype=np.float64)), dtype=np.float64)


def _usac_params(cfg: TwoViewConfig, threshold: float, seed: int) -> "cv2.UsacParams":
    score, lo, polisher = _METHODS[str(cfg.method)]
    p = cv2.UsacParams()
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = getattr(cv2, score)
    p.loMethod = getattr(cv2, lo)
    p.loIterations = LOCAL_OPTIM_ITERATIONS
    p.loSampleSize = LOCAL_OPTIM_SAMPLE_SIZE.get(str(cfg.method), LOCAL_OPTIM_SAMPLE_SIZE_DEFAULT)
    p.final_polisher = getattr(cv2, polisher)
    p.final_polisher_iterations = POLISHER_ITERATIONS
    p.maxIterations = int(cfg.max_iters)
    p.confidence = float(cfg.confidence)
    p.threshold = float(threshold)
    p.randomGeneratorState = int(seed) & 0x7FFFFFFF
    p.isParallel = False
    return p


def solve_essential(
    x1: np.ndarray, x2: np.ndarray, focal: float, cfg: TwoViewConfig, seed: int
) -> tuple[Rigid3, np.ndarray, np.ndarray] | None:
    """5-point + USAC on normalised coordinates ``x1``, ``x2`` (N, 2).

    The solver runs on ``focal * x`` with ``K = diag(focal, focal, 1)``: OpenCV's USAC estimators
    behave as documented only at pixel scale (measured on TUM pairs: median rotation error 0.45 deg
    at pixel scale against 0.76 deg on unit-focal coordinates with the threshold divided by f).

    Returns ``(cam2_from_cam1, E, inlier_mask)`` with a unit-norm translation, ``E`` for normalised
    coordinates, and the mask of essential-matrix inliers that are also in front of both cameras;
    None when no model is found.

    OpenCV's USAC rather than pycolmap's estimators (``bench/bench_vs_pycolmap.py``, rows "4 relative pose",
    2026-12-18): at the same 1 px, ``pycolmap.estimate_relative_pose`` ties on TUM (median 1.455 vs 1.486 deg
    over the gated pairs), is 4x worse on fountain (0.059 vs 0.240 deg), and is 7-10x slower per pair; with
    ``refine_relative_pose`` or ``estimate_essential_matrix`` it ties at best, still 7-10x slower.
    """
    if len(x1) < 5:
        return None
    K = np.diag([focal, focal, 1.0])
    p1 = np.ascontiguousarray(x1 * focal)
    p2 = np.ascontiguousarray(x2 * focal)
    E, mask = cv2.findEssentialMat(p1, p2, K, K, None, None, _usac_params(cfg, cfg.threshold_px, seed))
    if E is None or mask is None or E.shape[0] < 3:
        return None
    best = None
    for k in range(E.shape[0] // 3):  # several solutions may come back stacked
        Ek = E[3 * k : 3 * k + 3]
        n, R, t, pose_mask = cv2.recoverPose(Ek, p1, p2, K, mask=mask.copy())
        if best is None or n > best[0]:
            best = (n, Ek, R, t, pose_mask)
    n, Ek, R, t, pose_mask = best
    if n < 5:
        return None
    t = t.reshape(3)
    return Rigid3(np.asarray(R, dtype=np.float64), t / np.linalg.norm(t)), np.asarray(Ek, dtype=np.float64), pose_mask.ravel() > 0


PROBE_MIN_ITERATIONS = 50


def without_probe(cfg: TwoViewConfig) -> TwoViewConfig:
    """``cfg`` with the probe off: every pair gets the full USAC run."""
    return replace(cfg, probe_confidence=0.0)


def config_for_images(cfg: TwoViewConfig, num_images: int) -> TwoViewConfig:
    """``cfg`` for a run of ``num_images`` images: the probe off below ``cfg.probe_min_images``."""
    return cfg if num_images >= cfg.probe_min_images else without_probe(cfg)


def probe_iterations(num_matches: int, cfg: TwoViewConfig) -> int:
    """The probe's budget for a pair of ``num_matches`` matches: the iterations after which a pair with exactly
    ``cfg.min_inliers`` true inliers has had an all-inlier 5-point sample with probability ``cfg.probe_confidence``
    (at least :data:`PROBE_MIN_ITERATIONS`); 0 (no probe) when that is not below ``cfg.max_iters`` or the probe is off."""
    if cfg.probe_confidence <= 0 or num_matches <= 0:
        return 0
    ratio = min(1.0, cfg.min_inliers / num_matches)
    miss = 1.0 - ratio**5
    need = 1 if miss <= 0 else math.ceil(math.log(1.0 - cfg.probe_confidence) / math.log(miss))
    need = max(need, PROBE_MIN_ITERATIONS)
    return need if need < cfg.max_iters else 0


def triangulation_angles_deg(cam2_from_cam1: Rigid3, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Angle between the two viewing rays of each correspondence (midpoint triangulation), degrees."""
    if len(x1) == 0:
        return np.zeros(0)
    X = midpoints(cam2_from_cam1, x1, x2)
    c2 = cam2_from_cam1.inverse().t  # centre of camera 2 in camera-1 coordinates
    v1 = X
    v2 = X - c2
    cos = (v1 * v2).sum(1) / np.maximum(np.linalg.norm(v1, axis=1) * np.linalg.norm(v2, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def pair_seed(base: int, i: int, j: int, purpose: str = "five_point") -> int:
    """Deterministic per-pair random state, one stream per purpose: ``five_point`` (USAC's generator),
    ``direction`` (:func:`translation_given_rotation`'s samples) and ``homography`` (the plane test of
    :mod:`prago_cli.stages.planar`). The formulas are the ones every recorded output was made with; they live
    here so that no caller invents another."""
    if purpose == "homography":
        return (int(base) * 1_000_033 + i * 7927 + j * 104_723 + 54_321) & 0x7FFFFFFF
    if purpose == "direction":
        return int(base) + i * 131 + j
    return (int(base) * 1_000_003 + i * 7919 + j * 104_729 + 12345) & 0x7FFFFFFF


def estimate_pair(
    i: int,
    j: int,
    cam_i: CameraSpec,
    cam_j: CameraSpec,
    feat_i: ImageFeatures,
    feat_j: ImageFeatures,
    matches: np.ndarray,
    boxes_i: ImageBoxes,
    boxes_j: ImageBoxes,
    cfg: TwoViewConfig = TwoViewConfig(),
    box_cfg: BoxAssociationConfig = BoxAssociationConfig(),
    seed: int = 0,
) -> PairGeometry:
    """Box association and relative pose of one pair; ``status`` says why a pair is not an edge."""
    num_matches = int(len(matches))
    box_matches = associate_boxes(feat_i.keypoints, feat_j.keypoints, matches, boxes_i, boxes_j, box_cfg)
    geom = PairGeometry(i=i, j=j, num_matches=num_matches, box_matches=box_matches, status="ok")
    if len(box_matches) < box_cfg.min_box_matches:
        geom.status = "few_boxes"
        return geom
    if num_matches < cfg.min_matches:
        geom.status = "few_matches"
        return geom
    if cfg.keypoints == "in_boxes":
        used = matches[matches_in_box_pairs(feat_i.keypoints, feat_j.keypoints, matches, boxes_i, boxes_j, box_matches)]
    else:
        used = matches
    geom.num_used = int(len(used))
    if len(used) < cfg.min_matches:
        geom.status = "few_matches"
        return geom
    x1 = normalise_keypoints(cam_i, feat_i.keypoints[used[:, 0]])
    x2 = normalise_keypoints(cam_j, feat_j.keypoints[used[:, 1]])
    focal = 0.5 * (cam_i.mean_focal + cam_j.mean_focal)
    sol = None
    probe = probe_iterations(len(used), cfg)
    if probe:  # the probe (TwoViewConfig): the same seed, fewer iterations
        sol = solve_essential(x1, x2, focal, replace(cfg, max_iters=probe), pair_seed(seed, i, j))
        # never above min_inliers: a pair the probe verifies gets the full run
        geom.probe_only = sol is None or int(sol[2].sum()) < min(cfg.probe_min_inliers, cfg.min_inliers)
    if not geom.probe_only:
        sol = solve_essential(x1, x2, focal, cfg, pair_seed(seed, i, j))
    if sol is None:
        geom.status = "ransac_failed"
        return geom
    return replace(geom, **_solution_fields(sol, used, x1, x2, cfg.min_inliers))


def _solution_fields(sol, used: np.ndarray, x1: np.ndarray, x2: np.ndarray, min_inliers: int) -> dict:
    """A 5-point solution (pose, E, inlier mask over ``used``) as :class:`PairGeometry` fields: the pose, its
    inliers and their median triangulation angle, and the status (``ok``, or ``few_inliers`` under ``min_inliers``)."""
    cam2_from_cam1, E, inl = sol
    angles = triangulation_angles_deg(cam2_from_cam1, x1[inl], x2[inl])
    n_inl = int(inl.sum())
    return {"cam2_from_cam1": cam2_from_cam1, "E": E, "inlier_matches": used[inl], "num_inliers": n_inl,
            "median_tri_angle_deg": float(np.median(angles)) if len(angles) else 0.0,
            "status": "ok" if n_inl >= min_inliers else "few_inliers"}


def estimate_all_pairs(
    cameras: list[CameraSpec],
    features: list[ImageFeatures],
    matches: dict[tuple[int, int], np.ndarray],
    boxes: list[ImageBoxes],
    cfg: TwoViewConfig = TwoViewConfig(),
    box_cfg: BoxAssociationConfig = BoxAssociationConfig(),
    num_threads: int = 2,
    seed: int = 0,
    progress: Progress | None = None,
) -> dict[tuple[int, int], PairGeometry]:
    """:func:`estimate_pair` over every matched pair, in parallel, results in pair order."""
    todo = sorted(matches)

    def work(p: tuple[int, int]) -> PairGeometry:
        i, j = p
        return estimate_pair(i, j, cameras[i], cameras[j], features[i], features[j], matches[p], boxes[i], boxes[j], cfg, box_cfg, seed)

    out: dict[tuple[int, int], PairGeometry] = {}
    with ThreadPoolExecutor(max_workers=max(1, num_threads)) as pool:
        for k, (p, g) in enumerate(zip(todo, pool.map(work, todo))):
            out[p] = g
            if progress:
                progress("two_view", k + 1, len(todo))
    return out


def translation_given_rotation(
    x1: np.ndarray, x2: np.ndarray, R: np.ndarray, focal: float, threshold_px: float = 2.0, num_samples: int = 64, seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """Best translation direction of a pair whose relative rotation is known (2-point RANSAC).

    With ``R`` fixed the epipolar constraint ``x2^T [t]x R x1 = 0`` reads ``t . ((R x1) x x2) = 0``, so two
    correspondences give ``t`` as a cross product. Inliers are judged by the Sampson distance (pixels,
    through ``focal``); the sign of ``t`` is chosen by cheirality.

    Args:
        x1, x2: (N, 2) normalised coordinates; R: rotation of ``cam2_from_cam1``.

    Returns:
        (unit t or None, (N,) inlier mask).
    """
    N = len(x1)
    mask = np.zeros(N, dtype=bool)
    if N < 2:
        return None, mask
    h1 = np.c_[x1, np.ones(N)] @ R.T
    h2 = np.c_[x2, np.ones(N)]
    normals = cross3(h1, h2)  # t . n_k = 0 for an exact correspondence
    rng = np.random.default_rng(seed)
    a = rng.integers(0, N, num_samples)
    b = rng.integers(0, N, num_samples)
    cand = cross3(normals[a], normals[b])
    nrm = np.linalg.norm(cand, axis=1)
    cand = cand[nrm > 1e-12] / nrm[nrm > 1e-12, None]
    if len(cand) == 0:
        return None, mask
    # Sampson distances of every correspondence under every candidate, (K, N)
    num = (cand @ normals.T) ** 2
    # (K, N) products of (K, 1) columns and contiguous (N,) rows
    c0, c1, c2 = cand[:, 0:1], cand[:, 1:2], cand[:, 2:3]
    p0, p1, p2 = np.ascontiguousarray(h1.T)  # R x1
    Ex1_0 = c1 * p2 - c2 * p1  # the first two rows of [t]x R x1
    Ex1_1 = c2 * p0 - c0 * p2
    # the first two rows of R^T (x2 x t) = (R^T x2) x (R^T t)
    tc = cand @ R  # rows: R^T t (K, 3)
    k0, k1, k2 = tc[:, 0:1], tc[:, 1:2], tc[:, 2:3]
    g0, g1, g2 = np.ascontiguousarray((h2 @ R).T)  # R^T x2
    Etx2_0 = g1 * k2 - g2 * k1
    Etx2_1 = g2 * k0 - g0 * k2
    den = Ex1_0**2 + Ex1_1**2 + Etx2_0**2 + Etx2_1**2
    err = np.sqrt(num / np.maximum(den, 1e-300)) * focal
    counts = (err < threshold_px).sum(1)
    k = int(np.argmax(counts))
    best_t, mask = cand[k], err[k] < threshold_px
    # cheirality: the sign of t is the one that puts most inliers in front of both cameras, and only
    # the inliers in front under that sign are kept
    if mask.any():
        inl_idx = np.flatnonzero(mask)
        front = _positive_depth(Rigid3(R, best_t), x1[mask], x2[mask])
        front_flipped = _positive_depth(Rigid3(R, -best_t), x1[mask], x2[mask])
        if front_flipped.sum() > front.sum():
            best_t, front = -best_t, front_flipped
        mask = np.zeros(N, dtype=bool)
        mask[inl_idx[front]] = True
    return best_t, mask


def _positive_depth(cam2_from_cam1: Rigid3, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N,) True where the midpoint triangulation lies in front of both cameras."""
    s1, s2, *_ = midpoint_depths(cam2_from_cam1, x1, x2)
    return (s1 > 0) & (s2 > 0)


def pair_matches_explained(
    x1: np.ndarray, x2: np.ndarray, R: np.ndarray, focal: float, cfg: TwoViewConfig, seed: int
) -> int:
    """Putative matches of a pair that some translation explains with its relative rotation ``R`` fixed
    (:func:`translation_given_rotation` at ``DIRECTION_THRESHOLD_FACTOR`` times the 5-point threshold).

    The score by which rotation hypotheses (the averager's starts, the networks' answers) are compared:
    it counts every putative match, so the image evidence judges, not the boxes.

    Args:
        x1, x2: (N, 2) normalised coordinates of the putative matches; R: rotation of ``cam2_from_cam1``.
        seed: the pair's ``pair_seed(base, i, j, "direction")``.
    """
    _, inl = translation_given_rotation(x1, x2, R, focal, cfg.threshold_px * DIRECTION_THRESHOLD_FACTOR, seed=seed)
    return int(inl.sum())


# ------------------------------------------------------------------------------------------ alternative poses

ALTERNATIVE_KINDS = ("in_boxes", "loose", "second")
LOOSE_THRESHOLD_FACTOR = 3.0  # "loose": the 5-point on all matches at this many times the inlier threshold
SAME_POSE_DEG = 1.0  # an alternative whose rotation is this close to the pair's own is not a new candidate


def alternative_poses(
    geom: PairGeometry,
    cam_i: CameraSpec,
    cam_j: CameraSpec,
    feat_i: ImageFeatures,
    feat_j: ImageFeatures,
    matches: np.ndarray,
    boxes_i: ImageBoxes,
    boxes_j: ImageBoxes,
    cfg: TwoViewConfig = TwoViewConfig(),
    seed: int = 0,
    kinds: tuple[str, ...] = ALTERNATIVE_KINDS,
) -> list[tuple[str, PairGeometry]]:
    """Candidate poses of an estimated pair beyond its 5-point on all matches (issue #17 item 2), each as a copy of
    ``geom`` with its own pose, essential matrix, inliers and support:

    - ``in_boxes``: the 5-point on the matches inside matched boxes (the paper's input);
    - ``loose``: the 5-point on all matches at :data:`LOOSE_THRESHOLD_FACTOR` times the threshold;
    - ``second``: the 5-point on the matches that the pair's own pose leaves out (a second model).

    Only candidates whose rotation differs from the pair's by more than :data:`SAME_POSE_DEG`, and from each other,
    are returned, in ``kinds`` order. Each candidate's status is ``ok`` or ``few_inliers`` as for the pair itself.
    Deterministic: every candidate uses the pair's USAC seed."""
    from prago_cli.geometry.rotations import angle_between

    if geom.cam2_from_cam1 is None or len(matches) < 5:
        return []
    i, j = geom.i, geom.j
    x1_all = normalise_keypoints(cam_i, feat_i.keypoints[matches[:, 0]])
    x2_all = normalise_keypoints(cam_j, feat_j.keypoints[matches[:, 1]])
    focal = 0.5 * (cam_i.mean_focal + cam_j.mean_focal)
    seen = [geom.cam2_from_cam1.R]
    out: list[tuple[str, PairGeometry]] = []
    for kind in kinds:
        c = cfg
        if kind == "in_boxes":
            sel = matches_in_box_pairs(feat_i.keypoints, feat_j.keypoints, matches, boxes_i, boxes_j, geom.box_matches)
        elif kind == "loose":
            sel = np.ones(len(matches), dtype=bool)
            c = replace(cfg, threshold_px=cfg.threshold_px * LOOSE_THRESHOLD_FACTOR)
        elif kind == "second":
            own = {(int(a), int(b)) for a, b in geom.inlier_matches}
            sel = np.array([(int(a), int(b)) not in own for a, b in matches], dtype=bool)
        else:
            raise ValueError(f"unknown alternative kind {kind!r} (expected one of {', '.join(ALTERNATIVE_KINDS)})")
        if int(sel.sum()) < max(cfg.min_matches, 5):
            continue
        x1, x2 = x1_all[sel], x2_all[sel]
        sol = solve_essential(x1, x2, focal, c, pair_seed(seed, i, j))
        if sol is None:
            continue
        pose = sol[0]
        if min(float(np.degrees(angle_between(pose.R[None], R[None])[0])) for R in seen) <= SAME_POSE_DEG:
            continue
        seen.append(pose.R)
        out.append((kind, replace(geom, **_solution_fields(sol, matches[sel], x1, x2, cfg.min_inliers), num_used=int(sel.sum()),
                                  probe_only=False, reliability=None)))
    return out
