"""Objectness boxes of simulated frames: z-buffer on box proxies, detector/proposal artefacts, oracle matching.

For one camera, :func:`render_frame` projects every entity box of a :class:`~prago_cli.lab.synth.scenes.Scene`,
draws the occluders far to near into a coarse id buffer (cells of ``GRID_PX`` pixels; the painter's
order uses the mean depth, supports and flat regions their farthest corner so that what stands on them
wins), and measures per entity the visible fraction (occlusion and truncation together) and the box of
its visible cells. Parts take their visibility from their parent, tables from their top.

:func:`detect` turns a rendered frame into objectness boxes in one of two styles (:class:`BoxStyle`):

* ``detector``: an OLN-like class-agnostic detector. Each visible entity fires with a probability that
  grows with its objectness, visible fraction and size; clusters of look-alikes sometimes give one group
  box, neighbouring objects sometimes merge into one box, parts (drawers, cushions, screens) fire on
  their own; false positives on clutter; side noise ``N(0, (r * size)^2 + s^2)``; boxes under 15 px drop.
* ``proposal``: selective-search-like proposals as in ``../shared/data/*/boxes.json``: several jittered
  boxes per entity, groups and arbitrary unions of neighbouring entities, large background regions and
  clutter, filtered to area 2-60 % and aspect <= 4, greedy NMS at IoU 0.5, the top ``max_boxes`` (30).

:func:`match_pool` and :func:`finalize_pair` are the oracle of PoserNet's data (a box matches the box of the other image
that its projection overlaps): detections of the same entity match when the projected box, which carries
the first box's error over to the second view, overlaps the second box by ``oracle_iou``; then a share
of the matches is re-associated wrongly, preferably to a look-alike of the same cluster, else to a
nearby box of similar size, and unmatched boxes sometimes match spuriously.

Every box is ``[x_min, y_min, x_max, y_max]`` in pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import find_objects

from prago_cli.lab.synth.scenes import PART, Scene

__all__ = ["BoxStyle", "Detections", "FrameView", "MatchStyle", "PoolMatches", "box_iou", "detect", "finalize_pair", "match_pool", "render_frame", "visible_points"]

GRID_PX = 8  # z-buffer cell size, pixels
NEAR = 0.05  # near plane, metres
MIN_BOX_PX = 15.0  # boxes narrower or lower than this are dropped
_SHIFT = 2  # fixed-point bits for cv2.fillConvexPoly


@dataclass(frozen=True)
class BoxStyle:
    """How objectness boxes come out of a rendered frame (drawn per graph)."""

    kind: str = "detector"  # "detector" (OLN-like) | "proposal" (selective-search-like, top max_boxes after NMS)
    det_rate: float = 1.0  # scales each entity's detection probability
    min_vis: float = 0.3  # entities less visible than this are not detected (occlusion + truncation)
    noise_rel: float = 0.06  # side noise as a fraction of the box size
    noise_px: float = 3.0  # side noise floor, pixels
    fp_rate: float = 0.2  # clutter false positives per true detection
    merge_rate: float = 0.08  # chance that a detection merges with an overlapping neighbour
    group_rate: float = 0.3  # chance that a visible cluster of look-alikes also gives one group box
    part_rate: float = 1.0  # scales the detection probability of parts
    dup_rate: float = 1.2  # proposal style: extra jittered boxes per entity (Poisson mean)
    max_boxes: int = 40  # cap per image (PoserNet's loader keeps 40)
    nms_iou: float = 0.5  # proposal style
    min_area: float = 0.02  # proposal style: smallest box area, fraction of the image
    max_area: float = 0.6  # proposal style
    max_aspect: float = 4.0  # proposal style


@dataclass
class FrameView:
    """What one camera sees of the entities (noise-free)."""

    ids: np.ndarray  # (V,) visible entities
    box: np.ndarray  # (V, 4) boxes of their visible parts, pixels
    vis: np.ndarray  # (V,) visible fraction (1 - occlusion - truncation)
    idbuf: np.ndarray  # (H / GRID_PX, W / GRID_PX) int32: nearest occluder per cell, -1 for none
    width: int
    height: int


@dataclass
class Detections:
    """Objectness boxes of one frame, sorted by decreasing score."""

    xyxy: np.ndarray  # (D, 4)
    score: np.ndarray  # (D,)
    key: np.ndarray  # (D,) int: entity id, num_entities + cluster for a group box, < 0 unique (clutter, merges)
    clean: np.ndarray  # (D, 4) the noise-free box the detection comes from
    cluster: np.ndarray  # (D,) int: cluster of the entity (look-alikes), -1 if none

    def __len__(self) -> int:
        return int(len(self.xyxy))


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes (..., 4) broadcast against (..., 4)."""
    x1 = np.maximum(a[..., 0], b[..., 0])
    y1 = np.maximum(a[..., 1], b[..., 1])
    x2 = np.minimum(a[..., 2], b[..., 2])
    y2 = np.minimum(a[..., 3], b[..., 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    aa = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    ab = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(aa + ab - inter, 1e-9)


# ------------------------------------------------------------------------------------------- rendering


def render_frame(scene: Scene, corners: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int) -> FrameView:
    """Visibility and visible boxes of every entity seen by the camera ``cam_from_world = (R, t)``.

    ``corners`` are ``scene.corners()`` (passed in so that a graph computes them once).
    """
    N = len(corners)
    gw, gh = int(math.ceil(width / GRID_PX)), int(math.ceil(height / GRID_PX))
    idbuf = np.full((gh, gw), -1, dtype=np.int32)
    Xc = corners @ R.T + t  # (N, 8, 3)
    z = Xc[..., 2]
    n_front = (z > NEAR).sum(1)
    zc = np.maximum(z, NEAR)
    lim = 4.0 * (width + height)
    u = np.minimum(np.maximum(K[0, 0] * Xc[..., 0] / zc + K[0, 2], -lim), lim)
    v = np.minimum(np.maximum(K[1, 1] * Xc[..., 1] / zc + K[1, 2], -lim), lim)
    full = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], axis=1)  # (N, 4) unclipped
    on = (n_front > 0) & (full[:, 2] > 0) & (full[:, 0] < width) & (full[:, 3] > 0) & (full[:, 1] < height)
    key = np.where(scene.flat, z.max(1), z.mean(1))
    draw = np.flatnonzero(on & scene.occluder)
    draw = draw[np.argsort(-key[draw], kind="stable")]
    area = np.zeros(N)
    scale = float(1 << _SHIFT) / GRID_PX
    pts_all = (np.stack([u, v], axis=-1) * scale).astype(np.float32)  # (N, 8, 2) fixed-point grid coordinates
    inv_area = 1.0 / float(1 << (2 * _SHIFT))
    for k in draw.tolist():
        hull = cv2.convexHull(pts_all[k])
        area[k] = cv2.contourArea(hull) * inv_area
        cv2.fillConvexPoly(idbuf, hull.astype(np.int32), k, 8, _SHIFT)
    counts = np.bincount(idbuf.ravel() + 1, minlength=N + 1)[1:].astype(np.float64)
    vis = np.zeros(N)
    ok = area > 0
    vis[ok] = np.minimum(counts[ok] / np.maximum(area[ok], 1.0), 1.0)
    lo = np.array([0.0, 0.0, 0.0, 0.0])
    hi = np.array([width, height, width, height], dtype=np.float64)
    clipped = np.minimum(np.maximum(full, lo), hi)
    full_area = np.maximum((full[:, 2] - full[:, 0]) * (full[:, 3] - full[:, 1]), 1e-9)
    box = clipped.copy()
    seen = np.zeros(N, dtype=bool)
    drawn = np.flatnonzero(counts > 0)
    if len(drawn):
        slices = find_objects(idbuf + 1, max_label=N)
        cell = np.array([(slices[k][1].start, slices[k][0].start, slices[k][1].stop, slices[k][0].stop) for k in drawn.tolist()],
                        dtype=np.float64) * GRID_PX
        b = np.concatenate([np.maximum(clipped[drawn, :2], cell[:, :2]), np.minimum(clipped[drawn, 2:], cell[:, 2:])], axis=1)
        good = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
        box[drawn[good]] = b[good]
        seen[drawn[good]] = True
    # entities seen through a proxy: parts through their parent, tables through their top; groups and
    # stuff (their own proxy) are only truncated
    others = np.flatnonzero(on & ~scene.occluder)
    if len(others):
        prox = scene.proxy[others]
        own = prox == others
        g = others[own & (n_front[others] == 8)]
        vis[g] = (clipped[g, 2] - clipped[g, 0]) * (clipped[g, 3] - clipped[g, 1]) / full_area[g]
        seen[g] = True
        dep = others[~own]
        dep = dep[seen[scene.proxy[dep]]]
        if len(dep):
            p = scene.proxy[dep]
            part = scene.kind[dep] == PART
            bp = np.concatenate([np.maximum(clipped[dep, :2], box[p, :2]), np.minimum(clipped[dep, 2:], box[p, 2:])], axis=1)
            bt = np.stack([clipped[dep, 0], np.minimum(clipped[dep, 1], box[p, 1]), clipped[dep, 2], clipped[dep, 3]], axis=1)
            bb = np.where(part[:, None], bp, bt)
            frac = np.clip((bb[:, 2] - bb[:, 0]) * (bb[:, 3] - bb[:, 1]) / full_area[dep], 0.0, 1.0)
            valid = (bb[:, 2] > bb[:, 0]) & (bb[:, 3] > bb[:, 1])
            vis[dep] = np.where(part, vis[p] * frac, np.minimum(vis[p], frac))
            box[dep] = bb
            seen[dep] = valid
    w = box[:, 2] - box[:, 0]
    h = box[:, 3] - box[:, 1]
    keep = np.flatnonzero(seen & (vis > 0.02) & (w >= 4) & (h >= 4))
    return FrameView(keep, box[keep], vis[keep], idbuf, width, height)


def visible_points(scene: Scene, view: FrameView, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texture points seen by the camera: (P,) bool mask and (P, 2) exact projections (pixels).

    A point is seen when it is in front of the camera and inside the image, its face looks at the camera,
    and the id buffer's cell under it belongs to its own entity (room structure: to no entity).
    """
    X = scene.point_xyz @ R.T + t
    z = X[:, 2]
    zc = np.maximum(z, NEAR)
    uv = np.stack([K[0, 0] * X[:, 0] / zc + K[0, 2], K[1, 1] * X[:, 1] / zc + K[1, 2]], axis=1)
    centre = -R.T @ t
    facing = np.einsum("pi,pi->p", scene.point_normal, centre[None] - scene.point_xyz) > 0
    inside = (z > NEAR) & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
    m = inside & facing
    cu = np.clip((uv[:, 0] // GRID_PX).astype(np.int64), 0, view.idbuf.shape[1] - 1)
    cv = np.clip((uv[:, 1] // GRID_PX).astype(np.int64), 0, view.idbuf.shape[0] - 1)
    owner_cell = view.idbuf[cv, cu]
    m &= owner_cell == scene.point_owner
    return m, uv


# ------------------------------------------------------------------------------------------- detections


def _noisy(boxes: np.ndarray, rel: float, px: float, rng: np.random.Generator) -> np.ndarray:
    w = (boxes[:, 2] - boxes[:, 0])[:, None]
    h = (boxes[:, 3] - boxes[:, 1])[:, None]
    size = np.concatenate([w, h, w, h], axis=1)
    sd = np.sqrt((rel * size) ** 2 + px**2)
    return boxes + rng.normal(0.0, 1.0, boxes.shape) * sd


def _clip(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    hi = np.array([width, height, width, height], dtype=np.float64)
    out = np.minimum(np.maximum(boxes, 0.0), hi)
    lo_xy = np.minimum(out[:, :2], out[:, 2:])
    hi_xy = np.maximum(out[:, :2], out[:, 2:])
    return np.concatenate([lo_xy, hi_xy], axis=1)


def _expand(boxes: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """Scale boxes about their centres (proposals often take in some context)."""
    c = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    h = 0.5 * (boxes[:, 2:] - boxes[:, :2]) * np.asarray(factor)[:, None]
    return np.concatenate([c - h, c + h], axis=1)


def _random_boxes(n: int, width: int, height: int, rng: np.random.Generator, median_px: float, sigma: float) -> np.ndarray:
    if n <= 0:
        return np.zeros((0, 4))
    s = rng.lognormal(math.log(median_px), sigma, n)
    a = rng.lognormal(0.0, 0.5, n)
    w, h = s * np.sqrt(a), s / np.sqrt(a)
    cx, cy = rng.uniform(0, width, n), rng.uniform(0, height, n)
    return _clip(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1), width, height)


def _unions(view: FrameView, groups: list[np.ndarray]) -> np.ndarray:
    if not groups:
        return np.zeros((0, 4))
    idx = np.concatenate(groups)
    starts = np.r_[0, np.cumsum([len(g) for g in groups])[:-1]]
    b = view.box[idx]
    return np.stack([np.minimum.reduceat(b[:, 0], starts), np.minimum.reduceat(b[:, 1], starts),
                     np.maximum.reduceat(b[:, 2], starts), np.maximum.reduceat(b[:, 3], starts)], axis=1)


def _cluster_groups(scene: Scene, view: FrameView, min_vis: float) -> tuple[list[np.ndarray], list[int]]:
    """Visible members (indices into ``view``) of each cluster with at least two of them seen."""
    cl = scene.cluster[view.ids]
    out, ids = [], []
    for c in np.unique(cl[cl >= 0]):
        m = np.flatnonzero((cl == c) & (view.vis >= min_vis))
        if len(m) >= 2:
            out.append(m)
            ids.append(int(c))
    return out, ids


def _neighbour_unions(view: FrameView, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """``n`` unions of 2-4 neighbouring visible entities (box centres close to each other)."""
    V = len(view.ids)
    if V < 2 or n <= 0:
        return []
    c = 0.5 * (view.box[:, :2] + view.box[:, 2:])
    seeds = rng.integers(V, size=n)
    ks = rng.integers(2, 5, size=n)
    d = np.linalg.norm(c[seeds][:, None] - c[None], axis=-1)  # (n, V)
    order = np.argsort(d, axis=1)
    return [order[m, : int(ks[m])] for m in range(n)]


def detect(scene: Scene, view: FrameView, style: BoxStyle, rng: np.random.Generator) -> Detections:
    """Objectness boxes of one frame (see the module docstring for the two styles)."""
    W, H = view.width, view.height
    N = scene.num_entities
    V = len(view.ids)
    obj = scene.objectness[view.ids]
    kind = scene.kind[view.ids]
    obj = np.where(kind == PART, obj * style.part_rate, obj)
    wv = view.box[:, 2] - view.box[:, 0]
    hv = view.box[:, 3] - view.box[:, 1]
    f_vis = np.clip((view.vis - style.min_vis) / max(0.6 - style.min_vis, 1e-3), 0.0, 1.0)
    f_size = np.clip((np.minimum(wv, hv) - 12.0) / 18.0, 0.0, 1.0)
    boxes, clean, keys, scores = [], [], [], []
    uniq = -1

    if style.kind == "proposal":
        p = np.clip(style.det_rate * (0.35 + 0.65 * obj) * f_vis * f_size * 1.2, 0.0, 0.98)
        hit = np.flatnonzero(rng.random(V) < p)
        reps = 1 + rng.poisson(style.dup_rate, len(hit))
        idx = np.repeat(hit, reps)
        if len(idx):
            base = view.box[idx]
            factor = rng.lognormal(0.15, 0.3, len(idx))
            area = np.maximum((base[:, 2] - base[:, 0]) * (base[:, 3] - base[:, 1]), 1.0) / float(W * H)
            small = (area * factor**2 < style.min_area) & (rng.random(len(idx)) < 0.7)
            factor[small] = np.sqrt(rng.uniform(style.min_area, 3 * style.min_area, int(small.sum())) / area[small])
            jit = _expand(_noisy(base, style.noise_rel * 1.8, style.noise_px, rng), factor)  # context around small objects
            boxes.append(jit)
            clean.append(view.box[idx])
            keys.append(view.ids[idx])
            scores.append(obj[idx] * view.vis[idx] * rng.uniform(0.4, 1.0, len(idx)))
        groups, cids = _cluster_groups(scene, view, style.min_vis)
        gsel = [k for k in range(len(groups)) if rng.random() < min(1.0, 2.0 * style.group_rate)]
        if gsel:
            gb = _unions(view, [groups[k] for k in gsel])
            boxes.append(_noisy(gb, style.noise_rel, style.noise_px, rng))
            clean.append(gb)
            keys.append(np.array([N + cids[k] for k in gsel]))
            scores.append(rng.uniform(0.3, 0.9, len(gsel)))
        nb = _neighbour_unions(view, rng, int(rng.poisson(10)))
        if nb:
            ub = _unions(view, nb)
            boxes.append(_noisy(ub, style.noise_rel, style.noise_px, rng))
            clean.append(ub)
            keys.append(np.arange(uniq, uniq - len(nb), -1))
            uniq -= len(nb)
            scores.append(rng.uniform(0.1, 0.8, len(nb)))
        n_bg = int(rng.poisson(8))
        n_fp = int(rng.poisson(max(2.0, style.fp_rate * 40)))
        rb = np.concatenate([_random_boxes(n_bg, W, H, rng, 0.45 * math.sqrt(W * H), 0.35),
                             _random_boxes(n_fp, W, H, rng, 0.18 * math.sqrt(W * H), 0.4)])
        if len(rb):
            boxes.append(rb)
            clean.append(rb)
            keys.append(np.arange(uniq, uniq - len(rb), -1))
            uniq -= len(rb)
            scores.append(rng.uniform(0.0, 0.7, len(rb)))
    else:
        p = np.clip(style.det_rate * (0.45 + 0.55 * obj) * f_vis * f_size, 0.0, 0.97)
        hit = np.flatnonzero(rng.random(V) < p)
        hb = view.box[hit]
        hk = view.ids[hit]
        hs = obj[hit] * (0.5 + 0.5 * view.vis[hit]) + rng.normal(0, 0.1, len(hit))
        hc = hb.copy()
        # merges: a detection swallows an overlapping or touching neighbour
        if len(hit) >= 2 and style.merge_rate > 0:
            iou = box_iou(hb[:, None], hb[None])
            np.fill_diagonal(iou, 0.0)
            gone = np.zeros(len(hit), dtype=bool)
            for a in np.flatnonzero(rng.random(len(hit)) < style.merge_rate):
                if gone[a]:
                    continue
                cand = np.flatnonzero((iou[a] > 0.0) & ~gone)
                if len(cand) == 0:
                    continue
                b = int(cand[int(rng.integers(len(cand)))])
                hb[a] = [min(hb[a, 0], hb[b, 0]), min(hb[a, 1], hb[b, 1]), max(hb[a, 2], hb[b, 2]), max(hb[a, 3], hb[b, 3])]
                hc[a] = hb[a]
                hk[a] = uniq
                uniq -= 1
                gone[b] = True
            keep = ~gone
            hb, hc, hk, hs = hb[keep], hc[keep], hk[keep], hs[keep]
        if len(hb):
            boxes.append(_noisy(hb, style.noise_rel, style.noise_px, rng))
            clean.append(hc)
            keys.append(hk)
            scores.append(hs)
        groups, cids = _cluster_groups(scene, view, style.min_vis)
        gsel = [k for k in range(len(groups)) if rng.random() < style.group_rate]
        if gsel:
            gb = _unions(view, [groups[k] for k in gsel])
            boxes.append(_noisy(gb, style.noise_rel, style.noise_px, rng))
            clean.append(gb)
            keys.append(np.array([N + cids[k] for k in gsel]))
            scores.append(rng.uniform(0.2, 0.8, len(gsel)))
        n_fp = int(rng.poisson(style.fp_rate * max(len(hit), 3)))
        if n_fp:
            rb = _random_boxes(n_fp, W, H, rng, 0.12 * math.sqrt(W * H), 0.6)
            boxes.append(rb)
            clean.append(rb)
            keys.append(np.arange(uniq, uniq - n_fp, -1))
            uniq -= n_fp
            scores.append(rng.uniform(0.0, 0.6, n_fp))

    if not boxes:
        return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0, np.int64))
    xyxy = _clip(np.concatenate(boxes), W, H)
    cl = np.concatenate(clean)
    key = np.concatenate(keys).astype(np.int64)
    score = np.concatenate(scores)
    w = xyxy[:, 2] - xyxy[:, 0]
    h = xyxy[:, 3] - xyxy[:, 1]
    ok = (w >= MIN_BOX_PX) & (h >= MIN_BOX_PX)
    if style.kind == "proposal":
        a = w * h / float(W * H)
        asp = np.maximum(w / np.maximum(h, 1e-9), h / np.maximum(w, 1e-9))
        ok &= (a >= style.min_area) & (a <= style.max_area) & (asp <= style.max_aspect)
    xyxy, cl, key, score = xyxy[ok], cl[ok], key[ok], score[ok]
    order = np.argsort(-score, kind="stable")
    xyxy, cl, key, score = xyxy[order], cl[order], key[order], score[order]
    if style.kind == "proposal" and len(xyxy):
        keep = _nms(xyxy, style.nms_iou, style.max_boxes)
    else:
        keep = np.arange(min(len(xyxy), style.max_boxes))
    xyxy, cl, key, score = xyxy[keep], cl[keep], key[keep], score[keep]
    ent = np.where((key >= 0) & (key < N), key, 0)
    cluster = np.where((key >= 0) & (key < N), scene.cluster[ent], -1)
    return Detections(xyxy, score, key, cl, cluster)


def _nms(xyxy: np.ndarray, thr: float, top: int) -> np.ndarray:
    iou = box_iou(xyxy[:, None], xyxy[None])
    alive = np.ones(len(xyxy), dtype=bool)
    keep = []
    for k in range(len(xyxy)):
        if not alive[k]:
            continue
        keep.append(k)
        if len(keep) >= top:
            break
        alive &= iou[k] <= thr
    return np.array(keep, dtype=np.int64)


# ------------------------------------------------------------------------------------------- matching


@dataclass(frozen=True)
class MatchStyle:
    """The oracle's behaviour (drawn per graph)."""

    oracle_iou: float = 0.4  # projected box vs detection IoU for a match
    miss_rate: float = 0.05  # true matches lost anyway (occlusion differences, depth holes)
    wrong_rate: float = 0.10  # matches re-associated to another box
    spurious_rate: float = 0.03  # unmatched boxes matched to a similar-sized box anyway


def match_pool(dets: list[Detections], style: MatchStyle, rng: np.random.Generator, max_dup: int = 3) -> "PoolMatches":
    """Oracle decisions for every pair of a pool of frames at once (vectorised).

    For each pair ``a < b`` and each entity (or cluster group) detected in both, the oracle projects each
    box of the first view into the second (its error relative to its noise-free box carried over) and
    matches it to the box of the same entity that the projection overlaps most, one to one, among the
    ``max_dup`` best-scored boxes of that entity in each frame (proposals fire several times on one
    thing); a pair matches when that IoU reaches ``oracle_iou`` and the match is not lost (``miss_rate``). The number of spurious matches of
    unmatched boxes is drawn here too, so that :attr:`PoolMatches.counts` is final; which boxes they join
    and which true matches are re-associated wrongly is decided by :func:`finalize_pair` for the pairs
    that end up in a graph (the counts do not change).
    """
    F = len(dets)
    sizes = np.array([len(d) for d in dets], dtype=np.int64)
    off = np.r_[0, np.cumsum(sizes)]
    keys = [d.key for d in dets]
    allk = np.concatenate(keys) if F else np.zeros(0, np.int64)
    uk = np.unique(allk[allk >= 0])
    idx = np.full((F, len(uk), max_dup), -1, dtype=np.int64)
    for f, k in enumerate(keys):
        pos = np.flatnonzero(k >= 0)  # detections are sorted by score: earlier = better
        if len(pos) == 0:
            continue
        col = np.searchsorted(uk, k[pos])
        order = np.argsort(col, kind="stable")
        col, pos = col[order], pos[order]
        first = np.searchsorted(col, col, side="left")
        rank = np.arange(len(col)) - first
        ok = rank < max_dup
        idx[f, col[ok], rank[ok]] = pos[ok]
    have = idx[:, :, 0] >= 0
    ia, ib = np.triu_indices(F, k=1)
    common = have[ia] & have[ib]  # (pairs, keys)
    pr, kk = np.nonzero(common)
    a, b = ia[pr], ib[pr]
    if F:
        xyxy = np.concatenate([d.xyxy for d in dets])
        clean = np.concatenate([d.clean for d in dets])
    else:
        xyxy = clean = np.zeros((0, 4))
    if len(pr):
        da_ = idx[a, kk]  # (T, D) detection indices of the key in frame a (-1: none)
        db_ = idx[b, kk]
        T = len(pr)
        iou = np.full((T, max_dup, max_dup), -1.0)
        for u in range(max_dup):
            for v in range(max_dup):
                valid = (da_[:, u] >= 0) & (db_[:, v] >= 0)
                if not valid.any():
                    continue
                xa = off[a] + np.maximum(da_[:, u], 0)
                xb = off[b] + np.maximum(db_[:, v], 0)
                ca, cb = clean[xa], clean[xb]
                sa = np.maximum(np.c_[ca[:, 2] - ca[:, 0], ca[:, 3] - ca[:, 1]], 1.0)
                sb = np.c_[cb[:, 2] - cb[:, 0], cb[:, 3] - cb[:, 1]]
                proj = cb + (xyxy[xa] - ca) / np.tile(sa, 2) * np.tile(sb, 2)  # a's error carried into view b
                iou[:, u, v] = np.where(valid, box_iou(proj, xyxy[xb]), -1.0)
        # greedy one-to-one among the boxes of one entity: every box pair the oracle finds overlapping matches
        rows_t, rows_a, rows_b = [], [], []
        flat = iou.reshape(T, -1)
        for _round in range(max_dup):
            best = flat.argmax(1)
            val = flat[np.arange(T), best]
            ok = (val >= style.oracle_iou) & (rng.random(T) >= style.miss_rate)
            u, v = best // max_dup, best % max_dup
            t_ok = np.flatnonzero(val >= style.oracle_iou)
            keep = ok[t_ok]
            rows_t.append(t_ok[keep])
            rows_a.append(off[a[t_ok[keep]]] + da_[t_ok[keep], u[t_ok[keep]]])
            rows_b.append(off[b[t_ok[keep]]] + db_[t_ok[keep], v[t_ok[keep]]])
            # remove the used row and column
            r3 = flat.reshape(T, max_dup, max_dup)
            r3[t_ok, u[t_ok], :] = -1.0
            r3[t_ok, :, v[t_ok]] = -1.0
            if not (flat >= style.oracle_iou).any():
                break
        sel_t = np.concatenate(rows_t)
        ga = np.concatenate(rows_a).astype(np.int64)
        gb = np.concatenate(rows_b).astype(np.int64)
        pr, a, b = pr[sel_t], a[sel_t], b[sel_t]
    else:
        ga = gb = np.zeros(0, dtype=np.int64)
    true_count = np.bincount(pr, minlength=len(ia))
    spare = np.maximum(sizes[ia] - true_count, 0)
    spurious = rng.binomial(spare, style.spurious_rate) if len(ia) else np.zeros(0, np.int64)
    spurious = np.minimum(spurious, np.maximum(sizes[ib] - true_count, 0))
    counts = np.zeros((F, F), dtype=np.int64)
    counts[ia, ib] = true_count + spurious
    counts[ib, ia] = counts[ia, ib]
    order = np.argsort(pr, kind="stable")
    pr, ga, gb, a, b = pr[order], ga[order], gb[order], a[order], b[order]
    starts = np.searchsorted(pr, np.arange(len(ia) + 1))
    return PoolMatches(counts, ia, ib, starts, ga - off[a], gb - off[b], spurious)


@dataclass
class PoolMatches:
    """Oracle matches of all pairs of a pool (see :func:`match_pool`)."""

    counts: np.ndarray  # (F, F) matched detections per pair, final
    ia: np.ndarray  # (Q,) first frame of pair q
    ib: np.ndarray  # (Q,) second frame
    starts: np.ndarray  # (Q + 1,) pair q's true matches are rows starts[q]:starts[q + 1]
    da: np.ndarray  # detection index in frame ia
    db: np.ndarray  # detection index in frame ib
    spurious: np.ndarray  # (Q,) spurious matches to add

    def pair_index(self, a: int, b: int) -> int:
        """Index q of the pair (a, b), a < b, in the triu order."""
        F = len(self.counts)
        return a * F - a * (a + 1) // 2 + (b - a - 1)


def finalize_pair(pool: PoolMatches, a: int, b: int, da: Detections, db: Detections, style: MatchStyle,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Matched detection pairs of frames ``a < b``: (L, 2) indices into ``da`` and ``db``, and (L,) wrong flags.

    A share ``wrong_rate`` of the true matches is re-associated: to a look-alike of the same cluster
    detected in ``b`` if there is one, else to the nearest unmatched box of similar size (within 150 px);
    the spurious matches join unmatched boxes of similar size.
    """
    q = pool.pair_index(a, b)
    a_idx = pool.da[pool.starts[q]:pool.starts[q + 1]].copy()
    b_idx = pool.db[pool.starts[q]:pool.starts[q + 1]].copy()
    wrong = np.zeros(len(a_idx), dtype=bool)
    used_b = np.zeros(len(db), dtype=bool)
    used_b[b_idx] = True
    used_a = np.zeros(len(da), dtype=bool)
    used_a[a_idx] = True
    cb_ = 0.5 * (db.xyxy[:, :2] + db.xyxy[:, 2:])
    sz_b = np.sqrt(np.maximum((db.xyxy[:, 2] - db.xyxy[:, 0]) * (db.xyxy[:, 3] - db.xyxy[:, 1]), 1.0))
    for m in np.flatnonzero(rng.random(len(a_idx)) < style.wrong_rate):
        ai, bi = int(a_idx[m]), int(b_idx[m])
        c = da.cluster[ai]
        twins = np.flatnonzero((db.cluster == c) & (db.key != da.key[ai]) & ~used_b) if c >= 0 else np.zeros(0, np.int64)
        if len(twins):
            nb = int(twins[int(rng.integers(len(twins)))])
        else:
            ratio = sz_b / sz_b[bi]
            d = np.linalg.norm(cb_ - cb_[bi], axis=1)
            cand = np.flatnonzero(~used_b & (ratio > 0.5) & (ratio < 2.0) & (d < 150.0))
            if len(cand) == 0:
                continue
            nb = int(cand[np.argmin(d[cand])])
        used_b[bi] = False
        used_b[nb] = True
        b_idx[m] = nb
        wrong[m] = True
    extra_a, extra_b = [], []
    n_sp = int(pool.spurious[q])
    if n_sp:
        sz_a = np.sqrt(np.maximum((da.xyxy[:, 2] - da.xyxy[:, 0]) * (da.xyxy[:, 3] - da.xyxy[:, 1]), 1.0))
        for ai in rng.permutation(np.flatnonzero(~used_a))[:n_sp]:
            free = np.flatnonzero(~used_b)
            if len(free) == 0:
                break
            ratio = sz_b[free] / sz_a[ai]
            similar = free[(ratio > 0.6) & (ratio < 1.6)]
            cand = similar if len(similar) else free
            nb = int(cand[int(rng.integers(len(cand)))])
            used_b[nb] = True
            extra_a.append(int(ai))
            extra_b.append(nb)
    pairs = np.stack([np.r_[a_idx, extra_a], np.r_[b_idx, extra_b]], axis=1).astype(np.int64)
    wrong = np.r_[wrong, np.ones(len(extra_a), dtype=bool)]
    order = np.argsort(pairs[:, 0], kind="stable")
    return pairs[order], wrong[order]
