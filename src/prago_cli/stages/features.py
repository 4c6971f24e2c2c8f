"""Stage 1: local features and putative matches.

OpenCV SIFT with RootSIFT descriptors, optionally affine-simulated (``method="asift"``: SIFT also run
on the image tilted by sqrt 2 and 2 in several directions, so that views 30-70 degrees apart still
share matches; ``auto``, the default, does so only where SIFT falls short, see below), then for every
image pair mutual nearest neighbours that pass Lowe's ratio test. Matching is one matrix product of
unit RootSIFT descriptors per pair (the squared distance of unit vectors is ``2 - 2 cos``), which gives
the same matches as ``cv2.BFMatcher`` and runs several times faster.

``auto`` extracts and matches SIFT; the pipeline then calls :func:`upgrade_features` and
:func:`match_upgraded_pairs` for the images and pairs between the parts of the view graph that SIFT's
strong pairs leave apart (measured on the TUM subsets: the pairs 30-70 degrees apart, where SIFT finds
0-10 correct matches and asift 10-30), so the precise SIFT matches stay wherever they suffice.

Entry points: :func:`extract_features`, :func:`match_all_pairs`, :func:`upgrade_features`,
:func:`match_upgraded_pairs`.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import combinations
from typing import Callable

import cv2
import numpy as np

from prago_cli.io.conventions import colmap_to_opencv_pixels, opencv_to_colmap_pixels
from prago_cli.io.images import read_image
from prago_cli.types import ImageFeatures, ImageInfo, StrChoice

Progress = Callable[[str, int, int], None]


# OpenCV's SIFT builds its pyramid on a 2x upsampled image and maps back with x / 2 instead of
# (x + 0.5) / 2 - 0.5, which puts every keypoint 0.25 px right and down of its true place
# (measured: 0.252, 0.250 px on blobs). enable_precise_upscale=True removes the offset but also
# changes the keypoints, and measured worse on the TUM subsets (median 0.88 against 0.75 deg), so
# the offset is corrected instead (in the image SIFT ran on: with asift, in each simulated view).
SIFT_UPSCALE_OFFSET_PX = 0.25


class FeatureMethod(StrChoice):
    AUTO = "auto"
    SIFT = "sift"
    ASIFT = "asift"


@dataclass(frozen=True)
class FeaturesConfig:
    # auto (SIFT, then asift only for the pairs between the parts SIFT leaves apart: see
    # :func:`upgrade_features`) | sift | asift (affine-simulated SIFT everywhere: wide viewpoint changes, slower)
    method: FeatureMethod = FeatureMethod.AUTO
    max_num_features: int | None = None  # the strongest detections kept; None: 8000, asift 4000
    # auto's affine pass: the strongest detections kept (under asift's 4000: it runs on top of SIFT's pass;
    # on 7 TUM subsets 3000 placed as many cameras under 5 degrees as 4000, 1 s faster per 8 images)
    affine_num_features: int = 3000
    contrast_threshold: float = 0.01  # below OpenCV's 0.04: low-texture indoor views need more keypoints
    edge_threshold: float = 10.0  # OpenCV default
    max_image_size: int = 1600  # longer side larger than this is downscaled for extraction (0: never)
    num_threads: int = 2  # images extracted in parallel
    affine_tilts: int = 3  # asift: tilts sqrt(2)^k, k < affine_tilts (1, sqrt 2, 2: 10 views)
    affine_roll_step_deg: float = 72.0  # asift: rolls every affine_roll_step_deg / t degrees (ASIFT's 72)
    affine_merge_px: float = 1.0  # asift: detections this close (in the image SIFT ran on) are one keypoint
    affine_max_pairs: int = 40  # auto: at most this many pairs (most putative matches first) get the affine pass
    # auto: the pass's pairs may hold at most this many images (0: any): its cost is the images' asift extraction
    affine_max_images: int = 0
    # auto: a pair's re-estimate replaces its SIFT estimate only with at least this many times its inliers (0: off;
    # see pipeline._better). Off by default: at 1.3 ethiopianHead:30 went 38.5 -> 1.03 deg but ethiopianHead:20
    # 3.28 -> 30.0 deg (docs/benchmarks.md); the 20 TUM subsets' errors did not change
    affine_min_gain: float = 0.0
    # auto: a strong pair with fewer inliers that alone links two parts does not hold them together (0: any does)
    affine_bridge_min_inliers: int = 60

    def __post_init__(self) -> None:
        if self.method not in ("sift", "asift", "auto"):
            raise ValueError(f"unknown feature method {self.method!r} (sift, asift or auto)")
        if (self.max_num_features is not None and self.max_num_features < 1) or min(self.affine_tilts, self.affine_num_features) < 1 or min(self.affine_max_pairs, self.affine_max_images, self.affine_bridge_min_inliers) < 0:
            raise ValueError("need max_num_features, affine_num_features, affine_tilts >= 1 and affine_max_pairs, affine_max_images, affine_bridge_min_inliers >= 0")
        if self.affine_min_gain < 0:
            raise ValueError("need affine_min_gain >= 0 (0: off)")
        if self.max_image_size < 0 or self.contrast_threshold < 0 or self.edge_threshold <= 0 or self.affine_roll_step_deg <= 0:
            raise ValueError("need max_image_size >= 0 (0: never downscale), contrast_threshold >= 0, edge_threshold > 0 and affine_roll_step_deg > 0")

    @property
    def num_features(self) -> int:
        """``max_num_features`` or the method's default."""
        if self.max_num_features is not None:
            return self.max_num_features
        return 4000 if self.method == "asift" else 8000

    def affine(self) -> "FeaturesConfig":
        """The config of ``auto``'s affine pass: asift with ``affine_num_features`` (``max_num_features``
        sets auto's SIFT pass)."""
        return dataclasses.replace(self, method="asift", max_num_features=self.affine_num_features)


@dataclass(frozen=True)
class MatchingConfig:
    ratio: float = 0.8  # Lowe's ratio on descriptor distances
    mutual: bool = True  # keep only mutual nearest neighbours
    num_threads: int = 2  # pairs matched in parallel

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError("need 0 < ratio <= 1")


def _root_sift(desc: np.ndarray) -> np.ndarray:
    """SIFT -> RootSIFT (L1 normalise, square root); the result has unit L2 norm."""
    desc = desc.astype(np.float32)
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(desc, out=desc)


def _downscale(width: int, height: int, max_image_size: int) -> float:
    """The factor features are extracted at: the longer side brought down to ``max_image_size`` (0: never)."""
    longer = max(width, height)
    return max_image_size / float(longer) if max_image_size and longer > max_image_size else 1.0


def extract_one(image: ImageInfo, cfg: FeaturesConfig, plain: ImageFeatures | None = None) -> ImageFeatures:
    """SIFT keypoints (prago pixels) and RootSIFT descriptors of one image.

    ``plain``: with ``asift``, this image's SIFT features from the same settings (``auto``'s first pass, with
    their responses): they stand for the unwarped view, which is then not run again (a fifth of the time).
    Their cap (8000) holds every unwarped detection that the pass's own cap (3000 over all views) can keep.
    """
    gray, rgb = read_image(image.path)
    h, w = gray.shape
    factor = _downscale(w, h, cfg.max_image_size)
    if factor < 1.0:
        gray_small = cv2.resize(gray, (round(w * factor), round(h * factor)), interpolation=cv2.INTER_AREA)
    else:
        gray_small = gray
    # each side is rounded on its own: scale the axes separately
    sx = gray_small.shape[1] / float(w)
    sy = gray_small.shape[0] / float(h)
    view0 = None
    if plain is not None and cfg.method == "asift" and len(plain.responses) == len(plain):
        # back to the detections as SIFT made them in ``gray_small`` (the inverse of the mapping below);
        # the square of a RootSIFT descriptor is its SIFT descriptor up to scale, which RootSIFT ignores
        xy0 = (colmap_to_opencv_pixels(plain.keypoints) + 0.5) * np.array([sx, sy]) - 0.5
        view0 = (xy0, plain.scales.astype(np.float64) * 0.5 * (sx + sy), np.rad2deg(plain.orientations.astype(np.float64)) % 360.0,
                 np.square(plain.descriptors), plain.responses.astype(np.float64))
    xy_small, size, angle_deg, desc, response, extra_desc, extra_kp = _detect(gray_small, cfg, view0)
    if len(xy_small) == 0:
        return ImageFeatures(
            keypoints=np.zeros((0, 2)), descriptors=np.zeros((0, 128), np.float32),
            scales=np.zeros(0, np.float32), orientations=np.zeros(0, np.float32), colors=np.zeros((0, 3), np.uint8),
        )
    # OpenCV pixel centres are at integers; rescale about pixel centres, then shift to prago pixels.
    xy_cv = (xy_small + 0.5) / np.array([sx, sy]) - 0.5
    keypoints = opencv_to_colmap_pixels(xy_cv)
    scales = size.astype(np.float32) / np.float32(0.5 * (sx + sy))
    orientations = np.deg2rad(angle_deg).astype(np.float32)
    xi = np.clip(np.round(xy_cv[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(xy_cv[:, 1]).astype(int), 0, h - 1)
    colors = rgb[yi, xi].astype(np.uint8)
    return ImageFeatures(keypoints, _root_sift(desc), scales, orientations, colors, _root_sift(extra_desc), extra_kp,
                         response.astype(np.float32))


_NO_KEYPOINTS = (np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128), np.float32), np.zeros(0),
                 np.zeros((0, 128), np.float32), np.zeros(0, np.int64))


def _detect(gray: np.ndarray, cfg: FeaturesConfig, view0: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, ...]:
    """Keypoints of one grey image, from the ``max_num_features`` strongest detections:
    ``(xy, size, angle_deg, desc, response, extra_desc, extra_keypoint)`` (extras: see :class:`ImageFeatures`).

    ``xy`` are OpenCV pixel coordinates of this image (centres at integers) with SIFT's upscale offset
    removed (see :data:`SIFT_UPSCALE_OFFSET_PX`); ``size`` and ``angle_deg`` as OpenCV's keypoints have
    them (for asift mapped back to this image: size by the square root of the area change).

    ``asift`` runs SIFT on affine-warped copies of the image (:func:`_affine_views`) and maps each
    keypoint back through the inverse warp, the offset removed in the warped image where SIFT made it;
    detections of one place in several views become one keypoint with several descriptors
    (:func:`_merge_views`). ``cv2.AffineFeature`` does the same but maps keypoints back with a per-view bias
    (measured on blobs: 0.5 to 1.8 px), so it is not used. ``view0`` ``(xy, size, angle_deg, desc, response)``:
    the unwarped view's detections, already made (see :func:`extract_one`).
    """
    if cfg.method != "asift":  # sift, and auto's first pass
        sift = cv2.SIFT_create(nfeatures=cfg.num_features, contrastThreshold=cfg.contrast_threshold,
                               edgeThreshold=cfg.edge_threshold)
        kps, desc = sift.detectAndCompute(gray, None)
        if desc is None or not kps:
            return _NO_KEYPOINTS
        xy = np.array([k.pt for k in kps], dtype=np.float64) - SIFT_UPSCALE_OFFSET_PX
        return (xy, np.array([k.size for k in kps]), np.array([k.angle for k in kps]), desc,
                np.array([k.response for k in kps]), *_NO_KEYPOINTS[5:])
    sift = cv2.SIFT_create(nfeatures=0, contrastThreshold=cfg.contrast_threshold, edgeThreshold=cfg.edge_threshold)
    parts = [] if view0 is None else [view0]
    for v, (view, mask, A) in enumerate(_affine_views(gray, cfg.affine_tilts, cfg.affine_roll_step_deg)):
        if v == 0 and view0 is not None:
            continue  # the unwarped view, given
        kps, desc = sift.detectAndCompute(view, mask)
        if desc is None or not kps:
            continue
        xy_view = np.array([k.pt for k in kps], dtype=np.float64) - SIFT_UPSCALE_OFFSET_PX
        A_inv = np.linalg.inv(np.vstack([A, [0.0, 0.0, 1.0]]))[:2]
        xy = xy_view @ A_inv[:, :2].T + A_inv[:, 2]
        ang = np.deg2rad([k.angle for k in kps])
        d = np.stack([np.cos(ang), np.sin(ang)], axis=1) @ A_inv[:, :2].T
        size = np.array([k.size for k in kps]) * np.sqrt(abs(np.linalg.det(A_inv[:, :2])))
        parts.append((xy, size, np.rad2deg(np.arctan2(d[:, 1], d[:, 0])) % 360.0, desc, np.array([k.response for k in kps])))
    if not parts:
        return _NO_KEYPOINTS
    views = np.concatenate([np.full(len(p[0]), v) for v, p in enumerate(parts)])
    xy, size, angle, desc, response = (np.concatenate(c) for c in zip(*parts))
    # the strongest detections over all views (keeping the plain image's first measured worse on 8 TUM
    # subsets), ties broken by position: the choice never depends on the order of the views
    keep = np.lexsort((xy[:, 1], xy[:, 0], -response))[: cfg.num_features]
    keep = keep[np.lexsort((keep, views[keep]))]  # by view (plain image first), then detection order
    kept, e_rows, e_owner = _merge_views(xy[keep], size[keep], views[keep], cfg.affine_merge_px)
    kept, e_rows = keep[kept], keep[e_rows]
    return xy[kept], size[kept], angle[kept], desc[kept], response[kept], desc[e_rows], e_owner


def _same_place(xy_kept: np.ndarray, size_kept: np.ndarray, xy: np.ndarray, size: np.ndarray, radius_px: float) -> np.ndarray:
    """For each detection ``(xy, size)``: the kept keypoint it is (the nearest within ``radius_px`` whose
    scale is within 2x of its own), or -1."""
    from scipy.spatial import cKDTree

    owner = np.full(len(xy), -1, dtype=np.int64)
    if len(xy_kept) and len(xy):
        dist, nn = cKDTree(xy_kept).query(xy, k=1, distance_upper_bound=radius_px)
        hit = np.flatnonzero(np.isfinite(dist))
        ratio = size[hit] / np.maximum(size_kept[nn[hit]], 1e-9)
        same = hit[(ratio > 0.5) & (ratio < 2.0)]
        owner[same] = nn[same]
    return owner


def _merge_views(xy: np.ndarray, size: np.ndarray, views: np.ndarray, radius_px: float) -> tuple[np.ndarray, ...]:
    """One keypoint per place: a keypoint of a later view within ``radius_px`` of a kept one (scales within
    2x) adds its descriptor to the kept keypoint (``extra``) instead of becoming a keypoint of its own.

    The plain image's keypoints come first and keep their (most precise) positions: the simulated views'
    subsampling costs localisation (homography test: median 0.14 px plain, 0.38 px over all views), and
    one scene point must not become several keypoints of one image (tracks would see it twice).
    Returns row indices ``(kept, extra, extra_owner)``: the keypoints, the rows that become extra
    descriptors, and the keypoint (a position in ``kept``) each belongs to.
    """
    kept = np.flatnonzero(views == views.min()) if len(views) else np.zeros(0, np.int64)
    extra_rows: list[np.ndarray] = []
    extra_owner: list[np.ndarray] = []
    for v in np.unique(views)[1:]:
        rows = np.flatnonzero(views == v)
        owner = _same_place(xy[kept], size[kept], xy[rows], size[rows], radius_px)
        same = owner >= 0
        extra_rows.append(rows[same])
        extra_owner.append(owner[same])  # positions in ``kept`` so far (new keypoints are appended after)
        kept = np.concatenate([kept, rows[~same]])
    e_rows = np.concatenate(extra_rows) if extra_rows else np.zeros(0, np.int64)
    e_owner = np.concatenate(extra_owner).astype(np.int64) if extra_owner else np.zeros(0, np.int64)
    return kept, e_rows, e_owner


def _affine_views(gray: np.ndarray, num_tilts: int, roll_step_deg: float = 72.0):
    """The simulated views of ASIFT (Morel and Yu 2009): yields ``(view, mask, A)``, ``A`` (2, 3) mapping
    OpenCV pixel coordinates of ``gray`` to the view's.

    Tilts ``t = sqrt(2)^k`` for ``k < num_tilts``; for each, rolls ``phi`` in steps of ``roll_step_deg`` / t degrees
    below 180. A view rotates the image by ``phi`` (into its bounding box), blurs along x with
    ``sigma = 0.8 sqrt(t^2 - 1)`` and subsamples x by ``t``. Both warps are ``cv2.warpAffine`` with an
    explicit matrix in OpenCV coordinates, so ``A`` is exact.
    """
    h, w = gray.shape
    full = np.full((h, w), 255, np.uint8)
    yield gray, None, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    for k in range(1, num_tilts):
        t = np.sqrt(2.0) ** k
        step = roll_step_deg / t
        for phi in step * np.arange(int(np.ceil(180.0 / step - 1e-6))):  # below 180 (sqrt(2)^2 is 2 + 4e-16)
            c, s = np.cos(np.deg2rad(phi)), np.sin(np.deg2rad(phi))
            R = np.array([[c, -s], [s, c]])
            rc = corners @ R.T
            lo = rc.min(axis=0)
            size = np.ceil(rc.max(axis=0) - lo).astype(int)
            A_rot = np.hstack([R, (-0.5 - lo)[:, None]])
            rot = cv2.warpAffine(gray, A_rot, (int(size[0]), int(size[1])), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            m = cv2.warpAffine(full, A_rot, (int(size[0]), int(size[1])), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
            rot = cv2.GaussianBlur(rot, (0, 0), sigmaX=0.8 * np.sqrt(t * t - 1.0), sigmaY=0.01)
            # x_view = (x + 0.5) / t - 0.5: pixel areas scale about their corners
            A_sub = np.array([[1.0 / t, 0.0, 0.5 / t - 0.5], [0.0, 1.0, 0.0]])
            out_w = int(np.floor(size[0] / t))
            view = cv2.warpAffine(rot, A_sub, (out_w, int(size[1])), flags=cv2.INTER_LINEAR)
            mask = cv2.warpAffine(m, A_sub, (out_w, int(size[1])), flags=cv2.INTER_NEAREST)
            mask = cv2.erode(mask, np.ones((5, 5), np.uint8))  # no keypoints on the warped image's border
            A = A_sub @ np.vstack([A_rot, [0.0, 0.0, 1.0]])
            yield view, mask, A


@contextmanager
def _images_in_parallel(num_threads: int):
    """While images are extracted ``num_threads`` at a time, OpenCV's own threads are turned off (and
    restored after): two images at once with one OpenCV thread each measured 10 % faster than with two
    each for the affine pass on 2 cores (4.1 against 4.6 s for 8 images), the same for SIFT alone."""
    before = cv2.getNumThreads()
    if num_threads > 1:
        cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def extract_features(
    images: list[ImageInfo], cfg: FeaturesConfig = FeaturesConfig(), progress: Progress | None = None
) -> list[ImageFeatures]:
    """Extract features of every image, in image order (deterministic)."""
    out: list[ImageFeatures | None] = [None] * len(images)
    with _images_in_parallel(cfg.num_threads), ThreadPoolExecutor(max_workers=max(1, cfg.num_threads)) as pool:
        futures = [pool.submit(extract_one, im, cfg) for im in images]
        for k, fut in enumerate(futures):
            out[k] = fut.result()
            if progress:
                progress("features", k + 1, len(images))
    return out  # type: ignore[return-value]


MATCH_BLOCK_ROWS = 256  # keypoints of the first image per block of match_descriptors


def match_descriptors(
    desc1: np.ndarray, desc2: np.ndarray, cfg: MatchingConfig = MatchingConfig(),
    starts1: np.ndarray | None = None, starts2: np.ndarray | None = None,
) -> np.ndarray:
    """Mutual nearest neighbours passing the ratio test; (M, 2) int64 indices, sorted by the first column.

    ``starts``: the rows of ``desc`` are grouped by keypoint (keypoint ``k`` owns rows
    ``starts[k]:starts[k + 1]``, see :func:`keypoint_groups`); keypoints are then compared by their most
    similar pair of descriptors and the indices are keypoints. Without it every row is a keypoint.

    Row-wise reductions only (a column-wise argmax over the similarity matrix is ~40x slower): the
    mutual check compares each row's best similarity with its column's maximum. The similarities are
    computed and reduced :data:`MATCH_BLOCK_ROWS` keypoints at a time, never as one (N1, N2) matrix: on two
    fox images of 4,500 keypoints, 2 pairs at a time, 22.7 ms a pair against 31.6 ms, the same matches.
    """
    n1 = len(desc1) if starts1 is None else len(starts1)
    n2 = len(desc2) if starts2 is None else len(starts2)
    if n1 < 2 or n2 < 2:
        return np.zeros((0, 2), dtype=np.int64)
    best = np.empty(n1, dtype=np.int64)
    s1 = np.empty(n1, dtype=np.float32)
    s2 = np.empty(n1, dtype=np.float32)
    col_max = np.full(n2, -np.inf, dtype=np.float32)
    # blocks of MATCH_BLOCK_ROWS keypoints: each block's similarities stay in cache for the reductions
    for k0 in range(0, n1, MATCH_BLOCK_ROWS):
        k1 = min(n1, k0 + MATCH_BLOCK_ROWS)
        if starts1 is None:
            sim = desc1[k0:k1] @ desc2.T  # (B, N2) cosine similarity of unit descriptors
        else:
            r0, r1 = int(starts1[k0]), (int(starts1[k1]) if k1 < n1 else len(desc1))
            sim = _max_over_groups(desc1[r0:r1] @ desc2.T, starts1[k0:k1] - r0)
        if starts2 is not None:
            sim = _max_over_groups(np.ascontiguousarray(sim.T), starts2).T
        rows = np.arange(k1 - k0)
        b = sim.argmax(axis=1)
        best[k0:k1] = b
        s1[k0:k1] = sim[rows, b]
        if cfg.mutual:
            np.maximum(col_max, sim.max(axis=0), out=col_max)
        sim[rows, b] = -2.0  # below any cosine: the next max is the second-best neighbour
        s2[k0:k1] = sim.max(axis=1)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    keep = d1 < cfg.ratio * d2
    if cfg.mutual:
        keep &= s1 >= col_max[best]
    rows = np.arange(n1)
    return np.stack([rows[keep], best[keep]], axis=1).astype(np.int64)


def _max_over_groups(M: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Row-wise maximum over the groups of rows ``starts[k]:starts[k + 1]`` of ``M``: (len(starts), M.shape[1]).

    ``np.maximum.reduceat(M, starts, axis=0)``, 2.4x faster here: most groups are one row, so the maximum
    runs over the groups' second, third, ... rows at once (asift pair: 0.05 against 0.12 s)."""
    sizes = np.diff(np.append(starts, M.shape[0]))
    out = M[starts]
    for r in range(1, int(sizes.max()) if len(sizes) else 0):
        ks = np.flatnonzero(sizes > r)
        out[ks] = np.maximum(out[ks], M[starts[ks] + r])
    return out


def keypoint_groups(features: ImageFeatures) -> tuple[np.ndarray, np.ndarray | None]:
    """All descriptors of an image ordered by keypoint, and where each keypoint's rows start
    (``None`` when every keypoint has one descriptor): the input of :func:`match_descriptors`."""
    if len(features.extra_keypoint) == 0:
        return features.descriptors, None
    owner = np.concatenate([np.arange(len(features)), features.extra_keypoint])
    order = np.argsort(owner, kind="stable")
    stacked = np.concatenate([features.descriptors, features.extra_descriptors])[order]
    return stacked, np.searchsorted(owner[order], np.arange(len(features)))


def match_all_pairs(
    features: list[ImageFeatures],
    cfg: MatchingConfig = MatchingConfig(),
    pairs: list[tuple[int, int]] | None = None,
    progress: Progress | None = None,
) -> dict[tuple[int, int], np.ndarray]:
    """Putative matches for every pair ``(i, j)``, ``i < j`` (all pairs unless ``pairs`` is given)."""
    todo = list(combinations(range(len(features)), 2)) if pairs is None else sorted(pairs)
    out: dict[tuple[int, int], np.ndarray] = {}
    groups = [keypoint_groups(f) for f in features]

    def work(p: tuple[int, int]) -> np.ndarray:
        (d1, s1), (d2, s2) = groups[p[0]], groups[p[1]]
        return match_descriptors(d1, d2, cfg, s1, s2)

    with ThreadPoolExecutor(max_workers=max(1, cfg.num_threads)) as pool:
        for k, (p, m) in enumerate(zip(todo, pool.map(work, todo))):
            out[p] = m
            if progress:
                progress("matching", k + 1, len(todo))
    return out


@dataclass
class AffineUpgrade:
    """One image after ``auto``'s affine pass.

    ``union`` replaces the image's features: its SIFT keypoints first and unchanged (matches and inliers
    found so far keep their indices), then the affine keypoints that are none of them. ``affine`` holds
    the asift features that the upgraded pairs are matched with, and ``to_union`` (len(affine),) the index
    of each of its keypoints in ``union``.
    """

    union: ImageFeatures
    affine: ImageFeatures
    to_union: np.ndarray


def merge_affine(plain: ImageFeatures, affine: ImageFeatures, radius_px: float) -> AffineUpgrade:
    """Add ``affine``'s keypoints to ``plain``'s: one within ``radius_px`` of a plain keypoint with a scale
    within 2x is that keypoint (:func:`_same_place`, the rule of :func:`_merge_views`, so one scene point
    stays one keypoint of the image); the others are appended."""
    to_union = _same_place(plain.keypoints, plain.scales, affine.keypoints, affine.scales, radius_px)
    new = np.flatnonzero(to_union < 0)
    to_union[new] = len(plain) + np.arange(len(new))
    union = ImageFeatures(
        keypoints=np.concatenate([plain.keypoints, affine.keypoints[new]]),
        descriptors=np.concatenate([plain.descriptors, affine.descriptors[new]]),
        scales=np.concatenate([plain.scales, affine.scales[new]]),
        orientations=np.concatenate([plain.orientations, affine.orientations[new]]),
        colors=np.concatenate([plain.colors, affine.colors[new]]),
        extra_descriptors=plain.extra_descriptors, extra_keypoint=plain.extra_keypoint,
        responses=(np.concatenate([plain.responses, affine.responses[new]])
                   if len(plain.responses) == len(plain) and len(affine.responses) == len(affine) else np.zeros(0, np.float32)),
    )
    return AffineUpgrade(union, affine, to_union)


def upgrade_features(
    images: list[ImageInfo], plain: list[ImageFeatures], cfg: FeaturesConfig = FeaturesConfig(),
    progress: Progress | None = None,
) -> list[AffineUpgrade]:
    """``auto``'s affine pass for some images: asift features (:meth:`FeaturesConfig.affine`) merged into
    each image's SIFT features (:func:`merge_affine`), in image order."""
    acfg = cfg.affine()
    out: list[AffineUpgrade] = []
    with _images_in_parallel(cfg.num_threads), ThreadPoolExecutor(max_workers=max(1, cfg.num_threads)) as pool:
        for k, (im, p, a) in enumerate(zip(images, plain, pool.map(lambda ip: extract_one(ip[0], acfg, ip[1]), zip(images, plain)))):
            # the merge radius holds in the image SIFT ran on; keypoints are in the full image's pixels
            out.append(merge_affine(p, a, cfg.affine_merge_px / _downscale(im.width, im.height, cfg.max_image_size)))
            if progress:
                progress("features", k + 1, len(images))
    return out


def match_upgraded_pairs(
    upgrades: dict[int, AffineUpgrade], pairs: list[tuple[int, int]], cfg: MatchingConfig = MatchingConfig(),
    progress: Progress | None = None,
) -> dict[tuple[int, int], np.ndarray]:
    """Matches of ``pairs`` (both images upgraded) from their asift features, as indices of the union
    keypoints. Where two affine keypoints became one union keypoint, the match of the first is kept, so
    every keypoint appears at most once per pair."""
    if not pairs:
        return {}
    index = {k: n for n, k in enumerate(sorted(upgrades))}
    feats = [upgrades[k].affine for k in sorted(upgrades)]
    local = match_all_pairs(feats, cfg, pairs=[(index[i], index[j]) for i, j in pairs], progress=progress)
    out: dict[tuple[int, int], np.ndarray] = {}
    for i, j in sorted(pairs):
        m = local[(index[i], index[j])]
        m = np.stack([upgrades[i].to_union[m[:, 0]], upgrades[j].to_union[m[:, 1]]], axis=1)
        for col in (0, 1):
            m = m[np.sort(np.unique(m[:, col], return_index=True)[1])]
        out[(i, j)] = m[np.argsort(m[:, 0], kind="stable")]
    return out
