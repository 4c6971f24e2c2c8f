"""Synthetic scenes with exact ground truth for the prago stage tests.

A scene is a few compact "objects" (clusters of 3D points) on a table-sized area, seen by cameras
spread over an arc around it, all looking at the middle (OpenCV camera axes: x right, y down,
z forward; world z up). Everything the stages consume is produced from the exact geometry:

* :func:`make_scene`: ground-truth ``cam_from_world`` poses, a PINHOLE 640x480 camera, the points and
  their exact projections in prago pixels (COLMAP's convention: the centre of the top-left pixel is at
  (0.5, 0.5), so ``u = fx x / z + cx`` with ``cx = width / 2`` for a centred principal point);
* :func:`make_features`: :class:`~prago_cli.types.ImageFeatures` per camera with pixel noise,
  outliers and distractor keypoints; every 3D point owns one random unit descriptor, copied with
  small noise into each view, so mutual nearest-neighbour matching finds the true correspondences;
* :func:`make_boxes`: per view one box around the projected points of each visible object, with the
  object's ``instance`` id, in a per-view shuffled order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.types import CameraSpec, ImageBoxes, ImageFeatures

WIDTH, HEIGHT, FOCAL = 640, 480, 525.0


def pinhole_camera(width: int = WIDTH, height: int = HEIGHT, focal: float = FOCAL) -> CameraSpec:
    """PINHOLE camera with a centred principal point (COLMAP convention: ``cx = width / 2``)."""
    return CameraSpec("PINHOLE", width, height, (focal, focal, width / 2.0, height / 2.0), source="user")


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]), roll: float = 0.0) -> Rigid3:
    """``cam_from_world`` of an OpenCV camera at ``centre`` looking at ``target`` (y down, world ``up`` up)."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    world_from_cam_R = np.stack([x, y, z], axis=1)
    R = (so3_exp(np.array([0.0, 0.0, roll])) @ world_from_cam_R.T) if roll else world_from_cam_R.T
    return Rigid3(R, -R @ np.asarray(centre, float))


def project(camera: CameraSpec, pose: Rigid3, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projection of world points (N, 3) -> (prago pixels (N, 2), depths (N,)).

    PINHOLE in closed form; other models through pycolmap's ``img_from_cam`` (lens distortion). Points
    behind the camera get the (meaningless) pinhole formula of the PINHOLE case or NaN.
    """
    Xc = pose.apply(X)
    z = Xc[:, 2]
    if camera.model == "PINHOLE":
        fx, fy, cx, cy = camera.params[:4]
        zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
        return np.stack([fx * Xc[:, 0] / zs + cx, fy * Xc[:, 1] / zs + cy], axis=1), z
    uv = np.full((len(X), 2), np.nan)
    front = z > 1e-9
    if front.any():
        uv[front] = np.asarray(camera.to_pycolmap().img_from_cam(Xc[front]), dtype=np.float64)
    return uv, z


@dataclass
class Scene:
    cam_from_world: list[Rigid3]
    camera: CameraSpec
    points: np.ndarray  # (P, 3)
    object_of_point: np.ndarray  # (P,) object index
    n_objects: int
    uv: np.ndarray  # (n_cams, P, 2) exact projections, prago pixels
    depth: np.ndarray  # (n_cams, P)
    visible: np.ndarray  # (n_cams, P) bool: in front and inside the image

    @property
    def n_cams(self) -> int:
        return len(self.cam_from_world)

    @property
    def cameras(self) -> list[CameraSpec]:
        return [self.camera] * self.n_cams

    @property
    def centres(self) -> np.ndarray:
        return np.array([p.centre() for p in self.cam_from_world])

    @property
    def rotations(self) -> np.ndarray:
        return np.array([p.R for p in self.cam_from_world])

    @property
    def size(self) -> float:
        """Largest distance between two camera centres."""
        c = self.centres
        return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=2)))

    def relative(self, i: int, j: int) -> Rigid3:
        """Ground-truth ``cam_j_from_cam_i`` (``x_j = R x_i + t``)."""
        return self.cam_from_world[j] * self.cam_from_world[i].inverse()

    def common(self, i: int, j: int) -> np.ndarray:
        """Indices of the points visible in both views."""
        return np.flatnonzero(self.visible[i] & self.visible[j])


def make_scene(
    rng: np.random.Generator,
    n_cams: int = 8,
    n_points: int = 600,
    n_objects: int = 6,
    distance: float = 5.0,
    arc_deg: float = 150.0,
    spread: float = 2.5,
    object_size: float = 1.0,
    elevation_deg: tuple[float, float] = (15.0, 35.0),
    heights: tuple[float, float] = (0.0, 2.0),
    camera: CameraSpec | None = None,
) -> Scene:
    """Objects (point clusters) within ``spread`` of the origin, cameras on an arc at ``distance``."""
    camera = camera or pinhole_camera()
    ang = rng.uniform(0, 2 * np.pi, n_objects)
    rad = spread * np.sqrt(rng.uniform(0.05, 1.0, n_objects))
    obj_centres = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(heights[0], heights[1], n_objects)], 1)
    obj = np.arange(n_points) % n_objects
    points = obj_centres[obj] + rng.uniform(-object_size / 2, object_size / 2, (n_points, 3))
    target = points.mean(0)
    az0 = rng.uniform(0, 2 * np.pi)
    poses = []
    step = np.deg2rad(arc_deg) / max(n_cams - 1, 1)
    for k in range(n_cams):
        az = az0 + k * step + rng.uniform(-0.15, 0.15) * step
        el = np.deg2rad(rng.uniform(*elevation_deg))
        d = distance * rng.uniform(0.9, 1.1)
        c = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        poses.append(look_at(c, target + rng.uniform(-0.2, 0.2, 3), roll=rng.uniform(-0.1, 0.1)))
    uv = np.zeros((n_cams, n_points, 2))
    depth = np.zeros((n_cams, n_points))
    for k, p in enumerate(poses):
        uv[k], depth[k] = project(camera, p, points)
    inside = (uv[..., 0] >= 1) & (uv[..., 0] <= camera.width - 1) & (uv[..., 1] >= 1) & (uv[..., 1] <= camera.height - 1)
    visible = (depth > 0.1) & inside & np.isfinite(uv).all(-1)
    return Scene(poses, camera, points, obj, n_objects, uv, depth, visible)


@dataclass
class SyntheticFeatures:
    features: list[ImageFeatures]
    point_ids: list[np.ndarray]  # per view (N,) 3D point of each keypoint, -1 for distractors
    outlier: list[np.ndarray]  # per view (N,) True where the keypoint was moved off its point
    base_descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 128), np.float32))

    def gt_matches(self, i: int, j: int, inliers_only: bool = False) -> np.ndarray:
        """(M, 2) keypoint pairs of views i and j that share a 3D point (sorted by the first index)."""
        pi, pj = self.point_ids[i], self.point_ids[j]
        lookup = {int(p): k for k, p in enumerate(pj) if p >= 0}
        out = []
        for a, p in enumerate(pi):
            b = lookup.get(int(p)) if p >= 0 else None
            if b is None:
                continue
            if inliers_only and (self.outlier[i][a] or self.outlier[j][b]):
                continue
            out.append((a, b))
        return np.array(out, dtype=np.int64).reshape(-1, 2)

    def unrelated_matches(self, i: int, j: int, n: int, seed: int) -> np.ndarray:
        """``n`` of the pair's true matches with their second keypoints shuffled: the boxes still match (the
        keypoints stay in their objects), the geometry is gone, as between two unrelated views."""
        r = np.random.default_rng(seed)
        m = self.gt_matches(i, j)
        m = m[r.choice(len(m), n, replace=False)].copy()
        m[:, 1] = r.permutation(m[:, 1])
        return m

    def is_true_match(self, i: int, j: int, m: np.ndarray) -> np.ndarray:
        """(M,) True where both keypoints are exact (non-outlier) observations of one 3D point."""
        m = np.asarray(m, dtype=np.int64).reshape(-1, 2)
        pa, pb = self.point_ids[i][m[:, 0]], self.point_ids[j][m[:, 1]]
        return (pa >= 0) & (pa == pb) & ~self.outlier[i][m[:, 0]] & ~self.outlier[j][m[:, 1]]


def random_unit(rng: np.random.Generator, n: int, dim: int = 128) -> np.ndarray:
    d = rng.normal(size=(n, dim))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def make_features(
    scene: Scene,
    rng: np.random.Generator,
    noise_px: float = 0.0,
    outlier_frac: float = 0.0,
    n_distractors: int = 0,
    desc_noise: float = 0.02,
) -> SyntheticFeatures:
    """Keypoints (shuffled per view) for every visible point, plus distractors with random descriptors.

    ``outlier_frac`` of each view's observations are moved to a random pixel (they keep the point's
    descriptor, so they are matched, wrongly). Noise is Gaussian with ``noise_px`` per axis.
    """
    P = len(scene.points)
    base = random_unit(rng, P)
    W, H = scene.camera.width, scene.camera.height
    feats, ids, outs = [], [], []
    for k in range(scene.n_cams):
        vis = np.flatnonzero(scene.visible[k])
        xy = scene.uv[k, vis] + rng.normal(scale=noise_px, size=(len(vis), 2)) if noise_px else scene.uv[k, vis].copy()
        out = rng.random(len(vis)) < outlier_frac
        xy[out] = rng.uniform([1, 1], [W - 1, H - 1], (int(out.sum()), 2))
        desc = base[vis] + rng.normal(scale=desc_noise, size=(len(vis), 128)).astype(np.float32)
        xy_d = rng.uniform([1, 1], [W - 1, H - 1], (n_distractors, 2))
        desc_d = random_unit(rng, n_distractors)
        xy = np.vstack([xy, xy_d])
        desc = np.vstack([desc, desc_d]).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        pid = np.r_[vis, -np.ones(n_distractors, dtype=np.int64)]
        out = np.r_[out, np.zeros(n_distractors, dtype=bool)]
        perm = rng.permutation(len(xy))
        n = len(xy)
        feats.append(
            ImageFeatures(
                keypoints=xy[perm].astype(np.float64),
                descriptors=desc[perm],
                scales=np.full(n, 2.0, np.float32),
                orientations=np.zeros(n, np.float32),
                colors=np.tile(np.array([[200, 100, 50]], np.uint8), (n, 1)),
            )
        )
        ids.append(pid[perm].astype(np.int64))
        outs.append(out[perm])
    return SyntheticFeatures(feats, ids, outs, base)


def make_boxes(
    scene: Scene,
    rng: np.random.Generator | None = None,
    margin: float = 4.0,
    min_points: int = 5,
    instances: bool = True,
) -> tuple[list[ImageBoxes], list[np.ndarray]]:
    """One box per object visible (``min_points`` projected points) in each view.

    Returns (boxes per view, object index of each box per view). Box order is shuffled per view when
    ``rng`` is given, so box indices differ between views.
    """
    W, H = scene.camera.width, scene.camera.height
    boxes, objects = [], []
    for k in range(scene.n_cams):
        rows, objs = [], []
        for o in range(scene.n_objects):
            sel = scene.visible[k] & (scene.object_of_point == o)
            if sel.sum() < min_points:
                continue
            uv = scene.uv[k, sel]
            x0, y0 = np.maximum(uv.min(0) - margin, 0.0)
            x1, y1 = uv.max(0) + margin
            rows.append([x0, y0, min(x1, W), min(y1, H)])
            objs.append(o)
        order = rng.permutation(len(rows)) if rng is not None else np.arange(len(rows))
        xyxy = np.array(rows, dtype=np.float64).reshape(-1, 4)[order]
        objs = np.array(objs, dtype=np.int64)[order]
        boxes.append(
            ImageBoxes(
                xyxy=xyxy,
                scores=np.ones(len(objs)),
                labels=["object"] * len(objs),
                instances=[f"obj{o}" if instances else None for o in objs],
            )
        )
        objects.append(objs)
    return boxes, objects


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(np.asarray(R1).T @ np.asarray(R2)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def direction_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def align_rotations(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Per-camera errors (degrees) after the best global gauge ``R_est_i G ~ R_gt_i`` (chordal fit)."""
    from prago_cli.geometry.rotations import angle_between, geodesic_l1_mean

    G = geodesic_l1_mean(np.swapaxes(R_est, -1, -2) @ R_gt)
    return np.degrees(angle_between(R_est @ G, R_gt))
