"""A small exact model (synthetic scene, its true points and tracks) for the COLMAP I/O and bundle-adjustment tests."""

from __future__ import annotations

import numpy as np

from prago_cli.types import ImageFeatures, ImageInfo, ModelResult
from synthetic import make_scene


def exact_model(seed: int = 3, n_cams: int = 5, n_points: int = 150, noise_px: float = 0.0):
    """(scene, images, features, model): every visible point of the scene observed by the cameras that see
    it (keypoint ``p`` of every image is point ``p``'s projection), at the true poses and points."""
    rng = np.random.default_rng(seed)
    scene = make_scene(rng, n_cams=n_cams, n_points=n_points)
    features = []
    for k in range(n_cams):
        kp = scene.uv[k] + rng.normal(0.0, noise_px, scene.uv[k].shape) if noise_px else scene.uv[k].copy()
        features.append(ImageFeatures(kp, np.zeros((n_points, 128), np.float32), np.zeros(n_points, np.float32),
                                      np.zeros(n_points, np.float32), np.full((n_points, 3), 200, np.uint8)))
    images = [ImageInfo(name=f"im{k:02d}.png", path=None, width=scene.camera.width, height=scene.camera.height) for k in range(n_cams)]
    tracks, xyz = [], []
    for p in range(n_points):
        cams = np.flatnonzero(scene.visible[:, p])
        if len(cams) >= 2:
            tracks.append(np.stack([cams, np.full(len(cams), p)], 1).astype(np.int64))
            xyz.append(scene.points[p])
    model = ModelResult(
        image_ids=list(range(n_cams)), cam_from_world={k: scene.cam_from_world[k] for k in range(n_cams)},
        points_xyz=np.array(xyz), points_rgb=np.full((len(xyz), 3), 200, np.uint8), points_error=np.zeros(len(xyz)),
        tracks=tracks, edges=[(0, 1)], stats={},
    )
    return scene, images, features, model
