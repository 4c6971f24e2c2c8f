"""Typed containers that flow between the stages.

Frames and units, once for the whole package:

* Images are indexed ``0..n-1`` in the sorted order of their names; an image's *name* is its path
  relative to the image folder with ``/`` separators (COLMAP's ``NAME``).
* Pixel coordinates (keypoints, boxes) use COLMAP's origin: the upper-left corner of the image is
  (0, 0), the centre of the upper-left pixel is (0.5, 0.5) (see :mod:`prago_cli.io.conventions`).
* ``cam_from_world`` maps world points into a camera (x right, y down, z forward);
  ``cam2_from_cam1`` of an edge ``(i, j)`` maps camera-i coordinates into camera j, ``x_j = R x_i + t``.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prago_cli.geometry.rigid import Rigid3


class StrChoice(str, enum.Enum):
    """A closed set of names for a config field (``method``, ``keypoints``, ...).

    Members compare, hash, format and serialise (json) as their string value, so ``cfg.method == "irls"``,
    ``f"{cfg.method}"`` and ``prago_run.json`` read as before; :mod:`prago_cli.config` turns strings from
    the command line, ``--set`` or a config file into members and rejects the others.
    """

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)


@dataclass(frozen=True)
class ImageInfo:
    """One input image."""

    name: str  # path relative to the image folder, '/'-separated (COLMAP NAME)
    path: Path  # absolute path on disk
    width: int
    height: int


@dataclass(frozen=True)
class CameraSpec:
    """Intrinsics in COLMAP's model names, parameter order and pixel convention."""

    model: str  # COLMAP model name, e.g. "PINHOLE"
    width: int
    height: int
    params: tuple[float, ...]
    source: str = "user"  # "user" | "file" | "exif" | "default": where the intrinsics came from

    @property
    def known(self) -> bool:
        """True when the intrinsics were given or read from EXIF (COLMAP's ``prior_focal_length``)."""
        return self.source in ("user", "file", "exif")

    def to_pycolmap(self, camera_id: int = 1):
        import pycolmap

        return pycolmap.Camera(
            model=self.model, width=int(self.width), height=int(self.height),
            params=np.asarray(self.params, dtype=np.float64), camera_id=int(camera_id),
        )

    @property
    def mean_focal(self) -> float:
        """Mean focal length in pixels (fx, fy averaged)."""
        return _mean_focal(self.model, self.params)


@functools.lru_cache(maxsize=1024)
def _mean_focal(model: str, params: tuple[float, ...]) -> float:
    import pycolmap

    cam = pycolmap.Camera(model=model, width=1, height=1, params=np.asarray(params, dtype=np.float64))
    return float(np.mean([params[k] for k in cam.focal_length_idxs()]))


@dataclass
class ImageBoxes:
    """Objectness boxes of one image, ``[x_min, y_min, x_max, y_max]`` in prago pixels."""

    xyxy: np.ndarray  # (K, 4) float64
    scores: np.ndarray  # (K,) float64, 1.0 where the file gave none
    labels: list[str | None] = field(default_factory=list)  # (K,)
    instances: list[str | None] = field(default_factory=list)  # (K,) declared instance ids, or None

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    @staticmethod
    def empty() -> "ImageBoxes":
        return ImageBoxes(np.zeros((0, 4)), np.zeros(0), [], [])


@dataclass
class ImageFeatures:
    """Local features of one image."""

    keypoints: np.ndarray  # (N, 2) float64, prago pixels
    descriptors: np.ndarray  # (N, 128) float32, RootSIFT, unit L2 norm
    scales: np.ndarray  # (N,) float32, SIFT scale (pixels of the original image)
    orientations: np.ndarray  # (N,) float32, radians
    colors: np.ndarray  # (N, 3) uint8, RGB at the keypoint
    # more descriptors of the same keypoints (asift: one per simulated view that found the keypoint again);
    # matching compares keypoints by their best pair of descriptors
    extra_descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 128), np.float32))  # (E, 128)
    extra_keypoint: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (E,) index into keypoints
    # (N,) SIFT's detector response where known (empty otherwise): auto's affine pass ranks the SIFT pass's
    # detections with its own views' by it instead of running SIFT on the image again
    responses: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass
class BoxMatches:
    """Matched boxes of an image pair ``(i, j)``."""

    pairs: np.ndarray  # (L, 2) int: box index in image i, box index in image j
    support: np.ndarray  # (L,) int: feature matches inside both boxes (also for declared instances)
    source: str = "features"  # "features" | "instances"

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    @staticmethod
    def empty(source: str = "features") -> "BoxMatches":
        return BoxMatches(np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64), source)


@dataclass
class PairGeometry:
    """Two-view result of an image pair ``(i, j)``, ``i < j``."""

    i: int
    j: int
    num_matches: int  # putative feature matches
    box_matches: BoxMatches
    status: str  # "ok" or why the pair is not an edge ("few_matches", "few_boxes", "ransac_failed", ...)
    cam2_from_cam1: Rigid3 | None = None  # camera i -> camera j, unit translation
    E: np.ndarray | None = None  # (3, 3) essential matrix in normalised coordinates
    inlier_matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))  # (P, 2) kp idx
    num_used: int = 0  # matches given to the solver (inside matched boxes, or all)
    num_inliers: int = 0  # inliers of the essential matrix that pass the cheirality check
    median_tri_angle_deg: float = 0.0  # median triangulation angle of the inliers
    probe_only: bool = False  # the estimate is two_view's short probe's, not a full USAC run (see TwoViewConfig)
    reliability: float | None = None  # P(rotation error < 5 deg) from stages.edge_reliability; None: not judged
    affine: bool = False  # the estimate is --features auto's affine pass's (asift matches), kept over the SIFT one

    @property
    def pair(self) -> tuple[int, int]:
        return (self.i, self.j)


@dataclass
class ModelResult:
    """One reconstructed connected component."""

    image_ids: list[int]  # image indices, sorted
    cam_from_world: dict[int, Rigid3]  # per image index
    points_xyz: np.ndarray  # (P, 3)
    points_rgb: np.ndarray  # (P, 3) uint8
    points_error: np.ndarray  # (P,) mean reprojection error, pixels
    tracks: list[np.ndarray]  # P arrays of shape (L, 2): (image index, keypoint index)
    edges: list[tuple[int, int]]  # view-graph edges used
    stats: dict = field(default_factory=dict)
    confidence: dict[int, float] = field(default_factory=dict)  # image index -> P(rotation error < 5 deg), from the averaging


@dataclass
class RunResult:
    """Everything ``pipeline.run`` produces; the CLI renders it and ``io`` writes it."""

    images: list[ImageInfo]
    cameras: list[CameraSpec]
    features: list[ImageFeatures]
    pairs: dict[tuple[int, int], PairGeometry]
    models: list[ModelResult]  # largest first
    left_out: dict[str, str]  # image name -> reason
    stats: dict
    timings: dict[str, float]
    config: dict
    warnings: list[str] = field(default_factory=list)


@dataclass
class Evidence:
    """What the stages up to two-view geometry produce (global image indices): the input of the view graph
    and of each component's reconstruction."""

    cameras: list[CameraSpec]
    boxes: list[ImageBoxes]
    features: list[ImageFeatures]
    matches: dict[tuple[int, int], np.ndarray]  # putative matches per pair, (M, 2) keypoint indices
    pairs: dict[tuple[int, int], PairGeometry]
    normalised: list[np.ndarray] = field(default_factory=list)  # per image (N, 2) undistorted camera coordinates
