"""Stage 3b: the planar two-fold ambiguity of a pair's relative pose.

Where nearly all of a pair's inliers lie on one plane (a table top, a floor, a facade), the essential matrix is
poorly determined: the plane's homography decomposes into two physically valid poses, and the 5-point solver may
return either. Measured on co3d_apple (window w004 of ``bench/bench_ba.py --per-scene 10``): 358 of the 368
inliers of frames 43-52 fit one homography at 2 px; the 5-point pose is 20.8 deg off, the homography's other
decomposition 0.71 deg. The wrong pose explains the pair's own matches slightly better (Sampson error median
0.24 px against 0.31 px), so no score on the pair itself can choose, and the averaging, which trusts the pair's 368
inliers, carried three cameras 21 deg off into the model; bundle adjustment cannot bring them back.

The other images can choose. For a planar pair ``(i, j)`` with its pose ``A`` (the 5-point's) and the other
decomposition ``B``, every third image ``k`` with estimated pairs to both gives the rotation ``R_jk R_ki``; it
*vouches* for the candidate within ``triplet_max_deg`` of it, with the weight ``min(inliers(i, k), inliers(k, j))``.
The pair takes ``B`` (its pose, essential matrix and the inliers that ``B`` explains) only where ``B``'s vouched
weight exceeds ``A``'s. The votes go in rounds: the first uses the pairs as the two-view stage left them, each later
one the poses the round before chose (a pair may go back), until a round changes nothing or ``rounds`` have run.
Within a round every vote uses the same poses, so the order of the pairs does not matter. In scenes where most pairs
are planar (real_train's fox: of 2,150 planar pairs in 200 graphs of 8 images, the 5-point pose is wrong on 1,470 and
the other decomposition right on 1,320 of those), wrong pairs vouch for each other's wrong poses: one round made
865 wrong pairs right and 33 right ones wrong, the rounds 1,158 and 0.

Entry point: :func:`resolve_planar_pairs`; the homography test of one pair is :func:`planar_alternative`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import angle_between
from prago_cli.stages.two_view import TwoViewConfig, pair_seed, triangulation_angles_deg, _positive_depth
from prago_cli.types import CameraSpec, PairGeometry

SAME_POSE_DEG = 1.0  # a decomposition this close to the pair's own rotation is the pair's own pose


@dataclass(frozen=True)
class PlanarConfig:
    enabled: bool = True
    # a pair is planar when this share of its 5-point inliers fits one homography
    min_plane_share: float = 0.9
    # the homography's inlier threshold, in multiples of two_view.threshold_px
    threshold_factor: float = 2.0
    # a third image vouches for a candidate pose when the rotation through it is this close to the candidate
    triplet_max_deg: float = 5.0
    # rounds of votes at most: each round's votes use the poses the previous round chose (1: the two-view poses only);
    # they stop when a round changes nothing (fox, 200 graphs of 8: 865 wrong pairs made right and 33 right ones
    # made wrong in 1 round, 1,158 and 0 in up to 8)
    rounds: int = 10

    def __post_init__(self) -> None:
        if not (0.0 < self.min_plane_share <= 1.0 and self.threshold_factor > 0 and self.triplet_max_deg > 0 and self.rounds >= 1):
            raise ValueError("need 0 < min_plane_share <= 1, threshold_factor > 0, triplet_max_deg > 0 and rounds >= 1")


def _homography_params(threshold_px: float, seed: int) -> "cv2.UsacParams":
    p = cv2.UsacParams()
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = cv2.SCORE_METHOD_MSAC
    p.loMethod = cv2.LOCAL_OPTIM_INNER_LO
    p.loIterations = 10
    p.loSampleSize = 14
    p.final_polisher = cv2.LSQ_POLISHER
    p.final_polisher_iterations = 10
    p.maxIterations = 2000
    p.confidence = 0.999
    p.threshold = float(threshold_px)
    p.randomGeneratorState = int(seed) & 0x7FFFFFFF
    p.isParallel = False
    return p


def plane_fit(x1: np.ndarray, x2: np.ndarray, focal: float, threshold_px: float, seed: int) -> tuple[np.ndarray | None, np.ndarray]:
    """The dominant homography of correspondences ``x1 -> x2`` ((N, 2) normalised coordinates).

    Returns ``(H, mask)``: the (3, 3) homography in normalised coordinates (``x2 ~ H x1``) and the (N,) inlier mask
    at ``threshold_px`` pixels (through ``focal``); ``(None, all False)`` when none is found."""
    mask = np.zeros(len(x1), dtype=bool)
    if len(x1) < 4:
        return None, mask
    H, m = cv2.findHomography(np.ascontiguousarray(x1 * focal), np.ascontiguousarray(x2 * focal), _homography_params(threshold_px, seed))
    if H is None or m is None:
        return None, mask
    scale = np.diag([focal, focal, 1.0])
    return np.linalg.inv(scale) @ H @ scale, m.ravel() > 0


def _sampson_px(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, focal: float) -> np.ndarray:
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, axis=1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * focal


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def planar_alternative(
    geom: PairGeometry, x1: np.ndarray, x2: np.ndarray, focal: float, cfg: PlanarConfig = PlanarConfig(),
    two_view_cfg: TwoViewConfig = TwoViewConfig(), seed: int = 0,
) -> tuple[float, PairGeometry | None]:
    """The plane share of an estimated pair and, where it is planar, its other pose.

    Args:
        geom: the pair as the two-view stage left it (``cam2_from_cam1`` set).
        x1, x2: (P, 2) normalised coordinates of ``geom.inlier_matches`` in images ``i`` and ``j``.
        focal: the pair's mean focal length (pixels), as the 5-point used.

    Returns:
        ``(share, alternative)``: the share of the inliers on the dominant homography, and, when it reaches
        ``cfg.min_plane_share``, a copy of ``geom`` with the homography's decomposition that is in front of both
        cameras and differs from ``geom``'s rotation by more than :data:`SAME_POSE_DEG` (its unit translation, its
        essential matrix, and the inliers that it explains at the 5-point threshold in front of both cameras);
        otherwise None."""
    if geom.cam2_from_cam1 is None or len(x1) < 8:
        return 0.0, None
    H, on_plane = plane_fit(x1, x2, focal, two_view_cfg.threshold_px * cfg.threshold_factor, pair_seed(seed, geom.i, geom.j, "homography"))
    share = float(on_plane.mean()) if H is not None else 0.0
    if H is None or share < cfg.min_plane_share:
        return share, None
    _, rotations, translations, normals = cv2.decomposeHomographyMat(H, np.eye(3))
    before = np.ascontiguousarray(x1[on_plane].reshape(-1, 1, 2), dtype=np.float32)  # OpenCV takes CV_32FC2 only
    after = np.ascontiguousarray(x2[on_plane].reshape(-1, 1, 2), dtype=np.float32)
    visible = cv2.filterHomographyDecompByVisibleRefpoints(rotations, normals, before, after)
    own = geom.cam2_from_cam1.R
    for k in ([] if visible is None else np.asarray(visible).ravel().tolist()):
        R = np.asarray(rotations[k], dtype=np.float64)
        if float(np.degrees(angle_between(R[None], own[None])[0])) <= SAME_POSE_DEG:
            continue
        t = np.asarray(translations[k], dtype=np.float64).ravel()
        if np.linalg.norm(t) < 1e-12:
            continue
        pose = Rigid3(R, t / np.linalg.norm(t))
        E = _skew(pose.t) @ pose.R
        explained = (_sampson_px(E, x1, x2, focal) < two_view_cfg.threshold_px) & _positive_depth(pose, x1, x2)
        n = int(explained.sum())
        if n < 5:
            continue
        angles = triangulation_angles_deg(pose, x1[explained], x2[explained])
        return share, replace(geom, cam2_from_cam1=pose, E=E, inlier_matches=geom.inlier_matches[explained], num_inliers=n,
                              median_tri_angle_deg=float(np.median(angles)),
                              status="ok" if n >= two_view_cfg.min_inliers else "few_inliers", reliability=None)
    return share, None


def _vouched(R: np.ndarray, through: list[tuple[np.ndarray, int]], max_deg: float) -> tuple[int, int]:
    """The weight and the number of the third images whose rotation ``R_jk R_ki`` is within ``max_deg`` of ``R``."""
    if not through:
        return 0, 0
    Rs = np.stack([r for r, _ in through])
    ang = np.degrees(angle_between(Rs, np.broadcast_to(R, Rs.shape)))
    ws = [w for (_, w), a in zip(through, ang) if a <= max_deg]
    return int(sum(ws)), len(ws)


def resolve_planar_pairs(
    pairs: dict[tuple[int, int], PairGeometry],
    normalised: list[np.ndarray],
    cameras: list[CameraSpec],
    cfg: PlanarConfig = PlanarConfig(),
    two_view_cfg: TwoViewConfig = TwoViewConfig(),
    seed: int = 0,
) -> tuple[dict[tuple[int, int], PairGeometry], dict]:
    """Give each planar pair the pose that the third images vouch for (see the module docstring).

    Args:
        pairs: the two-view stage's pairs, ``(i, j) -> PairGeometry`` with ``i < j``.
        normalised: per image, (N_k, 2) normalised keypoints (the keypoints' order).
        cameras: per image, its camera (for the pair's mean focal length).

    Returns:
        ``(pairs, report)``: a new dict with the changed pairs replaced (the others the same objects), and
        ``{"planar_pairs": n, "changed": [{"pair": (i, j), "plane_share", "vouched_before", "vouched_after",
        "rotation_change_deg", "inliers_before", "inliers_after"}, ...], "votes": {(i, j): (weight for the pair's own
        pose, third images, weight for the other, third images)}}``, the votes of the last round for every planar pair
        with another pose (``vouched_before`` / ``vouched_after`` of a changed pair are its votes)."""
    report: dict = {"planar_pairs": 0, "changed": []}
    if not cfg.enabled:
        return pairs, report
    ok = {p: g for p, g in pairs.items() if g.status == "ok" and g.cam2_from_cam1 is not None}
    neighbours: dict[int, set[int]] = {}
    for i, j in ok:
        neighbours.setdefault(i, set()).add(j)
        neighbours.setdefault(j, set()).add(i)
    alternatives: dict[tuple[int, int], tuple[float, PairGeometry]] = {}
    for (i, j), g in sorted(ok.items()):
        m = g.inlier_matches
        focal = 0.5 * (cameras[i].mean_focal + cameras[j].mean_focal)
        share, alt = planar_alternative(g, normalised[i][m[:, 0]], normalised[j][m[:, 1]], focal, cfg, two_view_cfg, seed)
        report["planar_pairs"] += share >= cfg.min_plane_share
        if alt is not None and alt.status == "ok":
            alternatives[(i, j)] = (share, alt)
    current = dict(ok)
    votes: dict[tuple[int, int], tuple[int, int, int, int]] = {}
    for _ in range(cfg.rounds):
        rel: dict[tuple[int, int], tuple[np.ndarray, int]] = {}  # (a, b) -> (R_b<-a, inliers), both directions
        for (i, j), g in current.items():
            rel[(i, j)] = (g.cam2_from_cam1.R, g.num_inliers)
            rel[(j, i)] = (g.cam2_from_cam1.R.T, g.num_inliers)
        chosen = {}
        for (i, j), (share, alt) in alternatives.items():
            through = []
            for k in sorted((neighbours[i] & neighbours[j]) - {i, j}):
                R_ki, n_ki = rel[(i, k)]
                R_jk, n_kj = rel[(k, j)]
                through.append((R_jk @ R_ki, min(n_ki, n_kj)))
            own, n_own = _vouched(ok[(i, j)].cam2_from_cam1.R, through, cfg.triplet_max_deg)
            other, n_other = _vouched(alt.cam2_from_cam1.R, through, cfg.triplet_max_deg)
            votes[(i, j)] = (own, n_own, other, n_other)
            chosen[(i, j)] = alt if other > own else ok[(i, j)]
        if all(current[p] is g for p, g in chosen.items()):
            break
        current.update(chosen)
    report["votes"] = votes
    out = dict(pairs)
    for (i, j), (share, alt) in sorted(alternatives.items()):
        if current[(i, j)] is not alt:
            continue
        g = ok[(i, j)]
        out[(i, j)] = alt
        own, n_own, other, n_other = votes[(i, j)]
        change = float(np.degrees(angle_between(alt.cam2_from_cam1.R[None], g.cam2_from_cam1.R[None])[0]))
        report["changed"].append({"pair": (i, j), "plane_share": round(share, 4), "vouched_before": own, "vouched_after": other,
                                  "rotation_change_deg": round(change, 3), "inliers_before": g.num_inliers, "inliers_after": alt.num_inliers})
    return out, report
