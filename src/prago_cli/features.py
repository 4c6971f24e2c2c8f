"""Stage 1: local features and putative matches.

OpenCV SIFT with RootSIFT descriptors, then for every image pair mutual nearest neighbours that pass
Lowe's ratio test. Matching is one matrix product of unit RootSIFT descriptors per pair (the squared
distance of unit vectors is ``2 - 2 cos``), which gives the same matches as ``cv2.BFMatcher`` and
runs several times faster.

Entry points: :func:`extract_features` and :func:`match_all_pairs`.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from itertools import combinations
from typing import Callable

import cv2
import numpy as np

from prago_cli.io.conventions import opencv_to_colmap_pixels
from prago_cli.io.images import read_image
from prago_cli.types import ImageFeatures, ImageInfo

Progress = Callable[[str, int, int], None]


SIFT_UPSCALE_OFFSET_PX = 0.25


@dataclass(frozen=True)
class FeaturesConfig:
    max_num_features: int = 8000  # keep the strongest keypoints
    contrast_threshold: float = 0.01  # below OpenCV's 0.04: low-texture indoor views need more keypoints
    edge_threshold: float = 10.0  # OpenCV default
    max_image_size: int = 1600  # longer side larger than this is downscaled for extraction (0: never)
    num_threads: int = 2  # images extracted in parallel


@dataclass(frozen=True)
class MatchingConfig:
    ratio: float = 0.8  # Lowe's ratio on descriptor distances
    mutual: bool = True  # keep only mutual nearest neighbours
    num_threads: int = 2  # pairs matched in parallel


def _root_sift(desc: np.ndarray) -> np.ndarray:
    """SIFT -> RootSIFT (L1 normalise, square root); the result has unit L2 norm."""
    desc = desc.astype(np.float32)
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(desc, out=desc)


def extract_one(image: ImageInfo, cfg: FeaturesConfig) -> ImageFeatures:
    """SIFT keypoints (prago pixels) and RootSIFT descriptors of one image."""
    gray, rgb = read_image(image.path)
    h, w = gray.shape
    if cfg.max_image_size and max(h, w) > cfg.max_image_size:
        factor = cfg.max_image_size / float(max(h, w))
        gray_small = cv2.resize(gray, (round(w * factor), round(h * factor)), interpolation=cv2.INTER_AREA)
    else:
        gray_small = gray
    # each side is rounded on its own: scale the axes separately
    sx = gray_small.shape[1] / float(w)
    sy = gray_small.shape[0] / float(h)
    sift = cv2.SIFT_create(
        nfeatures=cfg.max_num_features, contrastThreshold=cfg.contrast_threshold, edgeThreshold=cfg.edge_threshold
    )
    kps, desc = sift.detectAndCompute(gray_small, None)
    if desc is None or len(kps) == 0:
        return ImageFeatures(
            keypoints=np.zeros((0, 2)), descriptors=np.zeros((0, 128), np.float32),
            scales=np.zeros(0, np.float32), orientations=np.zeros(0, np.float32), colors=np.zeros((0, 3), np.uint8),
        )
    # OpenCV's SIFT builds its pyramid on a 2x upsampled image and maps back with x / 2 instead of
    # (x + 0.5) / 2 - 0.5, which puts every keypoint 0.25 px right and down of its true place
    # (measured: 0.252, 0.250 px on blobs). enable_precise_upscale=True removes the offset but also
    # changes the keypoints, and measured worse on the TUM subsets (median 0.88 against 0.75 deg), so
    # the offset is corrected here instead.
    xy_small = np.array([k.pt for k in kps], dtype=np.float64) - SIFT_UPSCALE_OFFSET_PX
    # OpenCV pixel centres are at integers; rescale about pixel centres, then shift to prago pixels.
    xy_cv = (xy_small + 0.5) / np.array([sx, sy]) - 0.5
    keypoints = opencv_to_colmap_pixels(xy_cv)
    scales = np.array([k.size for k in kps], dtype=np.float32) / np.float32(0.5 * (sx + sy))
    orientations = np.deg2rad(np.array([k.angle for k in kps], dtype=np.float32))
    xi = np.clip(np.round(xy_cv[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(xy_cv[:, 1]).astype(int), 0, h - 1)
    colors = rgb[yi, xi].astype(np.uint8)
    return ImageFeatures(keypoints, _root_sift(desc), scales, orientations, colors)


def extract_features(
    images: list[ImageInfo], cfg: FeaturesConfig = FeaturesConfig(), progress: Progress | None = None
) -> list[ImageFeatures]:
    """Extract features of every image, in image order (deterministic)."""
    out: list[ImageFeatures | None] = [None] * len(images)
    with ThreadPoolExecutor(max_workers=max(1, cfg.num_threads)) as pool:
        futures = [pool.submit(extract_one, im, cfg) for im in images]
        for k, fut in enumerate(futures):
            out[k] = fut.result()
            if progress:
                progress("features", k + 1, len(images))
    return out  # type: ignore[return-value]


def match_descriptors(desc1: np.ndarray, desc2: np.ndarray, cfg: MatchingConfig = MatchingConfig()) -> np.ndarray:
    """Mutual nearest neighbours passing the ratio test; (M, 2) int64 indices, sorted by the first column.

    Row-wise reductions only (a column-wise argmax over the similarity matrix is ~40x slower): the
    mutual check compares each row's best similarity with its column's maximum.
    """
    if len(desc1) < 2 or len(desc2) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    sim = desc1 @ desc2.T  # (N1, N2) cosine similarity of unit descriptors
    rows = np.arange(len(desc1))
    best = sim.argmax(axis=1)
    s1 = sim[rows, best].copy()
    col_max = sim.max(axis=0) if cfg.mutual else None
    sim[rows, best] = -2.0  # below any cosine: the next max is the second-best neighbour
    s2 = sim.max(axis=1)
    sim[rows, best] = s1
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    keep = d1 < cfg.ratio * d2
    if col_max is not None:
        keep &= s1 >= col_max[best]
    return np.stack([rows[keep], best[keep]], axis=1).astype(np.int64)


def match_all_pairs(
    features: list[ImageFeatures],
    cfg: MatchingConfig = MatchingConfig(),
    pairs: list[tuple[int, int]] | None = None,
    progress: Progress | None = None,
) -> dict[tuple[int, int], np.ndarray]:
    """Putative matches for every pair ``(i, j)``, ``i < j`` (all pairs unless ``pairs`` is given)."""
    todo = list(combinations(range(len(features)), 2)) if pairs is None else sorted(pairs)
    out: dict[tuple[int, int], np.ndarray] = {}

    def work(p: tuple[int, int]) -> np.ndarray:
        return match_descriptors(features[p[0]].descriptors, features[p[1]].descriptors, cfg)

    with ThreadPoolExecutor(max_workers=max(1, cfg.num_threads)) as pool:
        for k, (p, m) in enumerate(zip(todo, pool.map(work, todo))):
            out[p] = m
            if progress:
                progress("matching", k + 1, len(todo))
    return out
