"""Stage 7: tracks and multi-view triangulation.

Tracks are the connected components of the pairwise matches (union-find over ``(image, keypoint)``);
a track that holds two keypoints of one image is ambiguous and is dropped. With the global poses
known, the putative matches of *every* pair inside a model (edges or not) can first be re-verified
against the epipolar geometry of those poses, which lengthens tracks the way a global mapper's track
establishment does. Each track is triangulated by the multi-view DLT on undistorted, normalised
coordinates; observations behind a camera or with a reprojection error above the threshold are
removed one at a time (worst first) and the point re-triangulated; a point needs a triangulation
angle of at least ``min_tri_angle_deg`` and ``min_track_length`` observations (3: no two-view tracks), or
2 through an image that the longer tracks observe fewer than ``short_tracks_below_observations`` times (or, if
``short_tracks_below_shared`` is set, between two images that fewer longer tracks join).

Entry points: :func:`verify_matches_with_poses`, :func:`build_tracks`, :func:`triangulate_tracks`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import skew
from prago_cli.types import CameraSpec


@dataclass(frozen=True)
class TriangulationConfig:
    max_reproj_error_px: float = 4.0  # observations reprojecting further are removed
    min_tri_angle_deg: float = 1.5  # the widest pair of rays of a point must exceed this
    # points seen in fewer images are left out, as COLMAP's mapper leaves two-view tracks out of its triangulation and
    # GLOMAP out of its bundle adjustment: a wrong match in a two-view track has nothing to contradict it, and
    # `colmap bundle_adjuster`'s squared loss then weighs it fully. Measured (bench/bench_ba.py, docs/benchmarks.md,
    # issue #20): 3 against 2 lowers the median rotation error of colmap bundle_adjuster on prago's output and of
    # --bundle-adjust on all 6 bench sets (fountain 0.035 -> 0.027 and 0.025 -> 0.024 deg)
    min_track_length: int = 3
    # ... except through an image that the longer points observe fewer than this many times: its shorter tracks
    # (down to 2) are kept, so that no image of a model is left with too few observations to hold its pose
    # (0: never)
    short_tracks_below_observations: int = 100
    # ... and the two-view tracks of a pair of images that the longer points join fewer than this many times (0:
    # never): where a group of cameras hangs on the rest by a few dozen points, the two-view matches are most of
    # what holds their relative pose, and the averaging used them
    short_tracks_below_shared: int = 0
    reverify_all_pairs: bool = True  # re-verify putative matches of all pairs with the global poses
    max_epipolar_error_px: float = 2.0  # Sampson distance for re-verified matches


def sampson_error_px(
    x1: np.ndarray, x2: np.ndarray, cam2_from_cam1: Rigid3, focal: float
) -> np.ndarray:
    """Sampson distance (pixels, through ``focal``) of normalised correspondences (N, 2) under a pose."""
    t = cam2_from_cam1.t / max(np.linalg.norm(cam2_from_cam1.t), 1e-12)
    E = skew(t) @ cam2_from_cam1.R
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = (h2 * Ex1).sum(1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * focal


def verify_matches_with_poses(
    matches: dict[tuple[int, int], np.ndarray],
    normalised: list[np.ndarray],
    cam_from_world: dict[int, Rigid3],
    focals: list[float],
    max_error_px: float,
) -> dict[tuple[int, int], np.ndarray]:
    """Keep, for each pair of posed images, the putative matches consistent with the global poses."""
    out: dict[tuple[int, int], np.ndarray] = {}
    for (i, j), m in matches.items():
        if i not in cam_from_world or j not in cam_from_world or len(m) == 0:
            continue
        rel = cam_from_world[j] * cam_from_world[i].inverse()
        if np.linalg.norm(rel.t) < 1e-9:
            continue
        err = sampson_error_px(normalised[i][m[:, 0]], normalised[j][m[:, 1]], rel, 0.5 * (focals[i] + focals[j]))
        keep = m[err < max_error_px]
        if len(keep):
            out[(i, j)] = keep
    return out


def build_tracks(num_keypoints: list[int], pair_matches: dict[tuple[int, int], np.ndarray]) -> tuple[list[np.ndarray], int]:
    """Connected components of the match graph over all keypoints.

    Returns (tracks as (L, 2) int arrays of (image, keypoint) sorted by image, number of tracks dropped
    because they hold two keypoints of one image).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offsets = np.r_[0, np.cumsum(num_keypoints)].astype(np.int64)
    total = int(offsets[-1])
    if not pair_matches or total == 0:
        return [], 0
    a = np.concatenate([m[:, 0] + offsets[i] for (i, j), m in sorted(pair_matches.items())])
    b = np.concatenate([m[:, 1] + offsets[j] for (i, j), m in sorted(pair_matches.items())])
    graph = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(total, total))
    _, labels = connected_components(graph, directed=False)
    used = np.unique(np.r_[a, b])
    lab = labels[used]
    image_of = np.searchsorted(offsets, used, side="right") - 1
    kp_of = used - offsets[image_of]
    order = np.lexsort((kp_of, image_of, lab))
    lab, image_of, kp_of = lab[order], image_of[order], kp_of[order]
    # a track with two keypoints of one image is ambiguous: drop it whole
    same = (lab[1:] == lab[:-1]) & (image_of[1:] == image_of[:-1])
    conflicted = np.unique(lab[1:][same])
    ok = ~np.isin(lab, conflicted)
    lab, image_of, kp_of = lab[ok], image_of[ok], kp_of[ok]
    bounds = np.r_[0, np.flatnonzero(np.diff(lab)) + 1, len(lab)]
    obs = np.stack([image_of, kp_of], 1).astype(np.int64)
    tracks = [obs[s0:s1] for s0, s1 in zip(bounds[:-1], bounds[1:]) if s1 - s0 >= 2]
    return tracks, int(len(conflicted))


def _dlt(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched multi-view DLT. P: (T, L, 3, 4) projection matrices, x: (T, L, 2) normalised -> (T, 3)."""
    A = np.concatenate([x[..., 0:1] * P[..., 2, :] - P[..., 0, :], x[..., 1:2] * P[..., 2, :] - P[..., 1, :]], axis=1)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]
    w = X[:, 3:4]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return X[:, :3] / w


def _triangulate_group(G: np.ndarray, P_of: dict, pycams: dict, keypoints: list[np.ndarray],
                       normalised: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """DLT of T tracks of the same length L, ``G`` (T, L, 2) (image, keypoint). Returns the points (T, 3) and each
    observation's reprojection error (T, L) in pixels, inf where the point lies behind that camera."""
    L = G.shape[1]
    P = np.stack([[P_of[int(k)] for k in tr[:, 0]] for tr in G])  # (T, L, 3, 4)
    x = np.stack([[normalised[int(k)][int(q)] for k, q in tr] for tr in G])  # (T, L, 2)
    X = _dlt(P, x)
    Xc = np.einsum("tlij,tj->tli", P[..., :3], X) + P[..., 3]  # (T, L, 3) camera coordinates
    depth = Xc[..., 2]
    err = np.full(depth.shape, np.inf)
    for li in range(L):
        for k in np.unique(G[:, li, 0]):
            ok = (G[:, li, 0] == k) & (depth[:, li] > 1e-9)
            if ok.any():
                uv = np.asarray(pycams[int(k)].img_from_cam(Xc[ok, li]))
                err[ok, li] = np.linalg.norm(uv - keypoints[int(k)][G[ok, li, 1]], axis=1)
    return X, err


def triangulate_tracks(
    tracks: list[np.ndarray],
    cameras: list[CameraSpec],
    keypoints: list[np.ndarray],
    normalised: list[np.ndarray],
    cam_from_world: dict[int, Rigid3],
    cfg: TriangulationConfig = TriangulationConfig(),
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Triangulate and filter tracks.

    Args:
        tracks: (L, 2) arrays of (image index, keypoint index).
        keypoints: per image (N, 2) prago pixels; normalised: per image (N, 2) undistorted normalised coordinates.
        cam_from_world: poses of the images (tracks through other images lose those observations).

    Returns:
        (points (P, 3), tracks (P arrays (L, 2)), mean reprojection errors (P,) in pixels).

    Kept by hand (``bench/bench_vs_pycolmap.py``, rows "7 triangulation + filter", 2026-12-18): pycolmap's
    ``triangulate_multi_view_point`` + ``ObservationManager.filter_all_points3D`` at the same 4 px / 1.5 deg
    keeps 4.7 % more observations on TUM and 1.0 % fewer on fountain at the same error (0.49 / 0.41 px), in
    the same time; run on prago's output, pycolmap's filter finds nothing left to remove.
    """
    pycams = {k: cameras[k].to_pycolmap() for k in cam_from_world}
    P_of = {k: np.hstack([p.R, p.t[:, None]]) for k, p in cam_from_world.items()}
    centre_of = {k: p.centre() for k, p in cam_from_world.items()}
    cos_min = np.cos(np.deg2rad(cfg.min_tri_angle_deg))
    pts: list[np.ndarray] = []
    kept: list[np.ndarray] = []
    errs: list[float] = []
    posed = np.zeros(max([len(keypoints)] + [int(t[:, 0].max()) + 1 for t in tracks]), dtype=bool)
    posed[list(cam_from_world)] = True
    pending = [t if posed[t[:, 0]].all() else t[posed[t[:, 0]]] for t in tracks]
    shortest = 2 if cfg.short_tracks_below_observations > 0 or cfg.short_tracks_below_shared > 0 else max(2, cfg.min_track_length)
    for _round in range(4):
        pending = [t for t in pending if len(t) >= shortest]
        if not pending:
            break
        retry: list[np.ndarray] = []
        by_len: dict[int, list[np.ndarray]] = {}
        for t in pending:
            by_len.setdefault(len(t), []).append(t)
        for L, group in by_len.items():
            G = np.stack(group)  # (T, L, 2)
            X, err = _triangulate_group(G, P_of, pycams, keypoints, normalised)
            bad = ~np.all(err <= cfg.max_reproj_error_px, axis=1)
            for t_idx in np.flatnonzero(bad):  # drop the worst observation and try again
                e = err[t_idx]
                worst = int(np.argmax(np.where(np.isfinite(e), e, 1e300)))
                retry.append(np.delete(G[t_idx], worst, axis=0))
            good = np.flatnonzero(~bad)
            if len(good) == 0:
                continue
            centres = np.stack([[centre_of[int(k)] for k in tr[:, 0]] for tr in G[good]])  # (T, L, 3)
            rays = X[good][:, None, :] - centres
            rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
            min_cos = np.einsum("tai,tbi->tab", rays, rays).min(axis=(1, 2))
            for t_idx in good[min_cos <= cos_min]:
                pts.append(X[t_idx])
                kept.append(G[t_idx])
                errs.append(float(err[t_idx].mean()))
        pending = retry
    if not pts:
        return np.zeros((0, 3)), [], np.zeros(0)
    keep = _enough_views(kept, len(posed), cfg)
    if not keep.any():
        return np.zeros((0, 3)), [], np.zeros(0)
    return np.array(pts)[keep], [t for t, k in zip(kept, keep) if k], np.array(errs)[keep]


def triangulate_fixed_tracks(
    tracks: list[np.ndarray],
    cameras: list[CameraSpec],
    keypoints: list[np.ndarray],
    normalised: list[np.ndarray],
    cam_from_world: dict[int, Rigid3],
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Triangulate given tracks (DLT) with the poses fixed, keeping every observation: no reprojection,
    angle or length filter, as the tracks were chosen elsewhere (``--clean-tracks``). Only points behind one of
    their cameras are left out. Tracks through images without a pose lose those observations (and the track, under 2).

    Returns (points (P, 3), tracks (P arrays (L, 2)), mean reprojection errors (P,) in pixels)."""
    pts: list[np.ndarray] = []
    kept: list[np.ndarray] = []
    errs: list[float] = []
    pycams = {k: cameras[k].to_pycolmap() for k in cam_from_world}
    P_of = {k: np.hstack([p.R, p.t[:, None]]) for k, p in cam_from_world.items()}
    by_len: dict[int, list[np.ndarray]] = {}
    for t in tracks:
        t = t[np.isin(t[:, 0], list(cam_from_world))]
        if len(t) >= 2:
            by_len.setdefault(len(t), []).append(t)
    for L, group in sorted(by_len.items()):
        G = np.stack(group)
        X, err = _triangulate_group(G, P_of, pycams, keypoints, normalised)
        front = np.all(np.isfinite(err), axis=1)
        for t_idx in np.flatnonzero(front):
            pts.append(X[t_idx])
            kept.append(G[t_idx])
            errs.append(float(err[t_idx].mean()))
    if not pts:
        return np.zeros((0, 3)), [], np.zeros(0)
    return np.array(pts), kept, np.array(errs)


def _enough_views(tracks: list[np.ndarray], num_images: int, cfg: TriangulationConfig) -> np.ndarray:
    """(P,) bool: the triangulated tracks of ``min_track_length`` observations or more, and the shorter ones through
    an image that those observe fewer than ``short_tracks_below_observations`` times, or between two images that
    fewer than ``short_tracks_below_shared`` of those join."""
    lengths = np.array([len(t) for t in tracks])
    long = lengths >= cfg.min_track_length
    if long.all() or (cfg.short_tracks_below_observations <= 0 and cfg.short_tracks_below_shared <= 0):
        return long
    keep = long.copy()
    if cfg.short_tracks_below_observations > 0:
        image = np.concatenate([t[:, 0] for t in tracks]).astype(np.int64)  # every observation's image
        track = np.repeat(np.arange(len(tracks)), lengths)  # and its track
        few = np.bincount(image[long[track]], minlength=num_images) < cfg.short_tracks_below_observations
        keep |= np.bincount(track, weights=few[image], minlength=len(tracks)) > 0
    if cfg.short_tracks_below_shared > 0:
        shared = _shared_points(tracks, long, num_images)
        two = np.flatnonzero(~keep & (lengths == 2))
        if len(two):
            ab = np.stack([tracks[k][:, 0] for k in two]).astype(np.int64)  # (S, 2) images of each two-view track
            keep[two] = shared[ab[:, 0], ab[:, 1]] < cfg.short_tracks_below_shared
    return keep


def _shared_points(tracks: list[np.ndarray], which: np.ndarray, num_images: int) -> np.ndarray:
    """(num_images, num_images) symmetric counts: how many of the tracks selected by ``which`` (P,) bool observe
    both images (a track holds at most one keypoint per image)."""
    flat = np.zeros(num_images * num_images, dtype=np.int64)
    by_len: dict[int, list[np.ndarray]] = {}
    for k in np.flatnonzero(which):
        by_len.setdefault(len(tracks[k]), []).append(tracks[k][:, 0])
    for L, group in by_len.items():
        ims = np.stack(group).astype(np.int64)  # (T, L)
        a, b = np.triu_indices(L, 1)
        np.add.at(flat, (ims[:, a] * num_images + ims[:, b]).ravel(), 1)
        np.add.at(flat, (ims[:, b] * num_images + ims[:, a]).ravel(), 1)
    return flat.reshape(num_images, num_images)
