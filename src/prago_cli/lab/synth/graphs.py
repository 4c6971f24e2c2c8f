"""Sampling 8-camera view graphs with PoserNet-style 5-point inputs from simulated scenes.

One graph (:func:`generate_graph`):

1. *Scene level* (shared by ``graphs_per_scene`` consecutive graphs, as 7-Scenes' graphs share scenes and
   frames; drawn afresh for every scene): a family (from ``SynthConfig.families``), a regime, the camera
   (focal length 520-600 px, principal point), the layout and texture of a room with 3-4 handheld
   trajectories (:func:`prago_cli.lab.synth.scenes.make_scene`), the box style and the oracle. A pool of
   ``pool_frames`` frames, stratified in time along the trajectories (about a second apart or more), is
   rendered, boxes are detected and the boxes of every pool pair matched by the oracle
   (:mod:`prago_cli.lab.synth.boxes`). A pair is covisible with ``min_box_matches`` (3) matched detections.
2. *Graph level* (every graph): the keypoint process, the 5-point solver settings and an edge-count
   target drawn around ``mean_edges`` (15.5 of 28, the paper's figure). ``num_cameras`` (8) pool frames
   are picked whose covisibility graph is connected and whose edge count is closest to the target
   (randomised greedy growth with restarts, then swaps); every picked camera sees at least
   ``min_shared_points`` texture points together with another picked one, so that no camera hangs on
   weak edges alone. A graph whose scene cannot give it such a set lays out scenes of its own.
3. For every covisible pair: keypoints on the texture points seen by both cameras (repeatability,
   1-1.5 px noise) inside matched box pairs, look-alike points where a box pair joins two members of a
   cluster (structured mismatches), a share of outliers re-assigned inside the partner box (or, less
   often, into another matched box); then OpenCV's 5-point solver with RANSAC and ``recoverPose`` on those
   keypoints (``feature_5pt``) and on the matched box centres (``bb_centre_5pt``). Failures are kept as
   missing entries with their reason; the support of each edge (keypoints, inliers, matched boxes,
   triangulation angle) goes into ``prago_support``.

Regimes:

* ``paper`` (default): the paper's data (OLN-like boxes mostly, SuperGlue-like keypoints inside boxes,
  20-45 % outliers, plain RANSAC with a 1-2.5 px threshold): a few-degree core, a heavy tail and
  chirality flips.
* ``clean``: what prago meets with SIFT and MAGSAC on real images (denser texture, 0.3-0.8 px noise, few
  random outliers, mostly proposal boxes, :func:`prago_cli.stages.two_view.solve_essential`'s MAGSAC++ with the
  pipeline's settings): sub-degree errors on well-supported pairs beside weak, wrong edges.
* ``mixed``: each scene is ``clean`` with probability ``SynthConfig.clean_share``, else ``paper``.

The 5-point solver of the ``paper`` regime is OpenCV's USAC framework configured as plain RANSAC
(uniform sampling, inlier-count score, no local optimisation, confidence 0.999) with an explicit random
state and an iteration budget drawn per edge in 40-200 (capped at 1.5 times the number of distinct
5-point samples). ``cv2.RANSAC`` itself costs about ten times more per iteration here (0.2 ms) and its
default budget (1000) would put the paper's 21,000 graphs far beyond half an hour on two cores; the
smaller budget adds failures on hard edges, which is part of the calibrated tail.

Graph ``k`` of a split depends only on ``(seed, split, k)`` and the configuration, never on the number of
worker processes (:func:`generate_graphs`).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import so3_exp
from prago_cli.lab.posernet_json import PoserCamera, PoserEdge, PoserGraph, relative_from_c2w
from prago_cli.lab.synth.boxes import BoxStyle, Detections, MatchStyle, detect, finalize_pair, match_pool, render_frame, visible_points
from prago_cli.lab.synth.scenes import FAMILY_NAMES, Scene, SceneParams, make_scene
from prago_cli.stages.two_view import TwoViewConfig, solve_essential, triangulation_angles_deg

__all__ = ["REGIMES", "GraphParams", "SynthConfig", "generate_graph", "generate_graphs", "graph_seed", "sample_params"]

REGIMES = ("paper", "clean", "mixed")
SPLIT_CODES = {"train": 1, "test": 2}  # mixed into the seed: a split's graph k differs from the other split's


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a generated set (everything else is randomised per graph)."""

    regime: str = "paper"  # paper | clean | mixed
    families: tuple[str, ...] = FAMILY_NAMES  # scene families graphs are drawn from (uniformly)
    num_cameras: int = 8  # nodes per graph (PoserNet's small graphs)
    min_box_matches: int = 3  # matched detections for a covisible pair (an edge)
    mean_edges: float = 15.5  # target mean edge count (the paper: 15.5 of 28)
    edges_sd: float = 3.5  # spread of the per-graph edge-count target
    edges_bias: float = 1.5  # targets are drawn around mean_edges - edges_bias: a dense pool cannot go below its
    # sparsest valid choice, which lifts the achieved mean above the target's by about this much (measured)
    single_component: bool = True  # reject graphs whose covisibility graph is disconnected
    box_style: str = "auto"  # auto (by regime) | detector | proposal
    clean_share: float = 0.5  # mixed regime: share of clean graphs
    image_size: tuple[int, int] = (640, 480)  # Kinect
    focal_range: tuple[float, float] = (520.0, 600.0)  # focal length, pixels, drawn per graph
    pool_frames: int = 28  # frames rendered per scene to choose the cameras from
    max_attempts: int = 40  # scenes laid out before a graph gives up (then it raises); parameters are redrawn every 5
    min_keypoints: int = 5  # fewer correspondences: the 5-point estimate is recorded as missing
    graphs_per_scene: int = 4  # consecutive graphs sharing one scene and its frames (1: every graph its own scene)
    min_shared_points: int = 120  # camera choice: each camera sees this many texture points with another one (0: off)

    def __post_init__(self) -> None:
        if self.regime not in REGIMES:
            raise ValueError(f"unknown regime {self.regime!r} (paper | clean | mixed)")
        if self.box_style not in ("auto", "detector", "proposal"):
            raise ValueError(f"unknown box style {self.box_style!r} (auto | detector | proposal)")
        unknown = [f for f in self.families if f not in FAMILY_NAMES]
        if unknown or not self.families:
            raise ValueError(f"unknown scene families {unknown} (known: {', '.join(FAMILY_NAMES)})")
        if self.num_cameras < 2 or self.num_cameras > self.pool_frames:
            raise ValueError("need 2 <= num_cameras <= pool_frames")


@dataclass(frozen=True)
class KeypointParams:
    """The keypoint measurement process of one graph."""

    repeatability: float = 0.75  # chance that a visible texture point is detected and matched in a view
    noise_px: float = 1.2  # keypoint localisation noise, pixels (per axis)
    outlier_rate: float = 0.4  # share of in-box correspondences re-assigned inside the partner box (mean)
    outlier_spread: float = 0.15  # per box pair, the share is drawn around outlier_rate with this deviation
    structured_share: float = 0.7  # of those, re-assigned to another seen point (rest: anywhere in the box)
    twin_rate: float = 0.7  # chance that a look-alike point of a wrongly matched cluster member is matched
    cross_share: float = 0.2  # of the outliers, re-assigned into another matched box of the second image
    false_rate: float = 0.0  # appearance matches per box pair (mean): keypoints paired that are not the same 3D point


@dataclass(frozen=True)
class SolverParams:
    """The 5-point estimation of one graph."""

    method: str = "ransac"  # "ransac": OpenCV USAC as plain RANSAC | "magsac": prago's two_view.solve_essential
    threshold_px: float = 1.0  # inlier threshold (Sampson), pixels
    confidence: float = 0.999
    max_iters: tuple[int, int] = (1000, 1000)  # RANSAC iteration budget, drawn per edge in this range


@dataclass(frozen=True)
class GraphParams:
    """Everything randomised for one graph."""

    regime: str
    family: str
    focal: float
    principal: tuple[float, float]
    scene: SceneParams
    boxes: BoxStyle
    match: MatchStyle
    keypoints: KeypointParams
    solver: SolverParams
    jitter_deg: float  # per-frame hand jitter of the orientation
    target_edges: int


def graph_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    """The seed sequence of graph ``index`` of ``split``."""
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, SPLIT_CODES.get(split, 3), int(index)])


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _scene_level(rng: np.random.Generator, cfg: SynthConfig, family: str | None = None) -> dict:
    """Family, regime, camera, scene, boxes and oracle: what the graphs of one scene share."""
    family = family or str(cfg.families[int(rng.integers(len(cfg.families)))])
    regime = cfg.regime
    if regime == "mixed":
        regime = "clean" if rng.random() < cfg.clean_share else "paper"
    W, H = cfg.image_size
    focal = _u(rng, *cfg.focal_range)
    principal = (W / 2 + _u(rng, -5, 5), H / 2 + _u(rng, -5, 5))
    if cfg.box_style == "auto":
        kind = ("proposal" if rng.random() < 0.25 else "detector") if regime == "paper" else ("proposal" if rng.random() < 0.8 else "detector")
    else:
        kind = cfg.box_style
    proposal = kind == "proposal"
    boxes = BoxStyle(
        kind=kind, det_rate=_u(rng, 0.9, 1.4), min_vis=_u(rng, 0.2, 0.4), noise_rel=_u(rng, 0.03, 0.10),
        noise_px=_u(rng, 2.0, 4.0), fp_rate=_u(rng, 0.1, 0.3), merge_rate=_u(rng, 0.05, 0.15),
        group_rate=_u(rng, 0.1, 0.4), part_rate=_u(rng, 0.5, 1.5), dup_rate=_u(rng, 1.0, 2.5),
        max_boxes=30 if proposal else 40,
    )
    match = MatchStyle(oracle_iou=_u(rng, 0.3, 0.5), miss_rate=_u(rng, 0.02, 0.10), wrong_rate=_u(rng, 0.05, 0.15),
                       spurious_rate=_u(rng, 0.0, 0.02))
    if regime == "paper":
        scene = SceneParams(
            object_scale=_u(rng, 0.8, 1.2), cluster_scale=_u(rng, 0.6, 1.4),
            texture_median=float(np.exp(rng.uniform(np.log(30.0), np.log(90.0)))), texture_sigma=_u(rng, 0.7, 1.1),
            texture_max=80, structure_density=_u(rng, 5.0, 20.0), region_density=_u(rng, 10.0, 50.0),
            num_trajectories=int(rng.integers(3, 5)), pause_prob=_u(rng, 0.1, 0.5),
        )
    else:
        scene = SceneParams(
            object_scale=_u(rng, 0.8, 1.2), cluster_scale=_u(rng, 0.6, 1.4),
            texture_median=float(np.exp(rng.uniform(np.log(30.0), np.log(150.0)))), texture_sigma=_u(rng, 0.6, 1.0),
            texture_max=300, structure_density=_u(rng, 4.0, 20.0), region_density=_u(rng, 40.0, 150.0),
            num_trajectories=int(rng.integers(3, 5)), pause_prob=_u(rng, 0.1, 0.5),
        )
    return dict(regime=regime, family=family, focal=focal, principal=principal, scene=scene, boxes=boxes, match=match,
                jitter_deg=_u(rng, 1.0, 3.0))


def _graph_level(rng: np.random.Generator, cfg: SynthConfig, regime: str) -> dict:
    """Keypoints, 5-point solver and edge-count target: drawn for every graph."""
    if regime == "paper":
        # repeatability down to 0.45 and up to 2.5 appearance matches per box pair: more edges rest on a
        # handful of true points among look-alike ones, where the 5-point solution is wrong as a whole and
        # often near 180 degrees (measured on 1000 test graphs, bench/bench_synth.py: 2.9 % of edges > 150
        # deg, 21 % > 30 deg, IRLS + BATA 6.9 deg; with (0.6-0.85, 0.3-1.5, outliers 0.15-0.35) it was 1.8 %,
        # 17.5 % and 5.9 deg; with repeatability 0.45-0.8, 3.0 %, 22 % and 8.0 deg, above the paper's range)
        kp = KeypointParams(repeatability=_u(rng, 0.45, 0.85), noise_px=_u(rng, 1.0, 1.5), outlier_rate=_u(rng, 0.1, 0.3),
                            outlier_spread=0.15, structured_share=_u(rng, 0.5, 0.9), twin_rate=_u(rng, 0.6, 1.0),
                            cross_share=_u(rng, 0.1, 0.5), false_rate=_u(rng, 0.5, 2.5))
        solver = SolverParams("ransac", threshold_px=_u(rng, 1.0, 2.5), confidence=0.999, max_iters=(40, 200))
    else:
        kp = KeypointParams(repeatability=_u(rng, 0.35, 0.8), noise_px=_u(rng, 0.3, 0.8), outlier_rate=_u(rng, 0.05, 0.3),
                            outlier_spread=0.1, structured_share=_u(rng, 0.2, 0.6), twin_rate=_u(rng, 0.4, 0.9))
        solver = SolverParams("magsac", threshold_px=1.0, confidence=0.9999, max_iters=(10000, 10000))
    n_pairs = cfg.num_cameras * (cfg.num_cameras - 1) // 2
    mean = (cfg.mean_edges - cfg.edges_bias) * n_pairs / 28.0
    target = int(np.clip(round(rng.normal(mean, cfg.edges_sd)), cfg.num_cameras - 1, n_pairs))
    return dict(keypoints=kp, solver=solver, target_edges=target)


def sample_params(rng: np.random.Generator, cfg: SynthConfig, family: str | None = None) -> GraphParams:
    """Draw the family, the regime and all measurement parameters of one graph (scene and graph level)."""
    sc = _scene_level(rng, cfg, family)
    return GraphParams(**sc, **_graph_level(rng, cfg, sc["regime"]))


# ------------------------------------------------------------------------------------------- frames


@dataclass
class _Frame:
    traj: int
    time: float
    world_from_cam: np.ndarray  # (4, 4)
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray
    view: object
    det: Detections


def _pool(scene: Scene, cfg: SynthConfig, p: GraphParams, K: np.ndarray, rng: np.random.Generator) -> list[_Frame]:
    n_traj = len(scene.trajectories)  # the scene's 2-3 sequences (only those a graph uses are laid out)
    trajs = np.arange(n_traj)
    per = np.full(n_traj, cfg.pool_frames // n_traj)
    per[: cfg.pool_frames - per.sum()] += 1
    corners = scene.corners()
    W, H = cfg.image_size
    frames: list[_Frame] = []
    for tr, m in zip(trajs, per):
        T = scene.trajectories[int(tr)]
        edges = np.linspace(0.0, T.duration, m + 1)
        times = edges[:-1] + (edges[1:] - edges[:-1]) * rng.uniform(0.2, 0.8, m)  # stratified: about a second apart or more
        poses = T.poses(times)
        for time, Twc in zip(times, poses):
            jitter = so3_exp(rng.normal(0.0, math.radians(p.jitter_deg), 3))
            Twc = Twc.copy()
            Twc[:3, :3] = Twc[:3, :3] @ jitter
            Twc[:3, 3] += rng.normal(0.0, 0.01, 3)
            R = Twc[:3, :3].T
            t = -R @ Twc[:3, 3]
            view = render_frame(scene, corners, R, t, K, W, H)
            det = detect(scene, view, p.boxes, rng)
            frames.append(_Frame(int(tr), float(time), Twc, R, t, view, det))
    return frames


def _select(adj: np.ndarray, n: int, target: int, rng: np.random.Generator, restarts: int = 8,
            strength: np.ndarray | None = None, bonus: float = 0.0, min_strong: int = 0) -> list[int] | None:
    """``n`` pool frames, connected in ``adj``, whose edge count is closest to ``target`` (randomised greedy).

    With ``strength`` (per pair: texture points both frames see) and ``min_strong``, a frame joins only
    through a partner it shares at least ``min_strong`` of them with, so that no camera hangs on weak
    edges alone (the frames of a 7-Scenes graph film the same textured scene); ``bonus`` (default 0)
    prefers candidates with strong links.
    """
    F = len(adj)
    A = adj.astype(np.int64)
    S = np.log1p(np.where(adj, strength, 0)) if strength is not None else np.zeros((F, F))
    strong = (strength >= min_strong) if (strength is not None and min_strong > 0) else None
    deg = A.sum(1)
    starts = np.flatnonzero(deg > 0)
    if len(starts) == 0:
        return None
    total_pairs = n * (n - 1) / 2.0
    best, best_gap = None, None
    for _ in range(restarts):
        sel = [int(starts[int(rng.integers(len(starts)))])]
        in_sel = np.zeros(F, dtype=bool)
        in_sel[sel[0]] = True
        edges = 0
        for k in range(1, n):
            links = A[:, in_sel].sum(1)
            cand = np.flatnonzero(~in_sel & (links > 0) & (strong[:, in_sel].any(1) if strong is not None else True))
            if len(cand) == 0:
                break
            want = target * (k + 1) * k / 2.0 / total_pairs - edges  # edges this step should add to stay on course
            gap = np.abs(links[cand] - want) + rng.uniform(0, 0.9, len(cand)) - bonus * S[np.ix_(cand, np.flatnonzero(in_sel))].max(1)
            c = int(cand[int(np.argmin(gap))])
            edges += int(links[c])
            sel.append(c)
            in_sel[c] = True
        if len(sel) < n:
            continue
        g = abs(edges - target)
        if best_gap is None or g < best_gap:
            best, best_gap = sel, g
            if g == 0:
                break
    if best is not None and best_gap:
        best, best_gap = _improve(best, A, strong, target, rng)
    return best


def _valid(sel: list[int], A: np.ndarray, strong: np.ndarray | None) -> bool:
    sub = A[np.ix_(sel, sel)] > 0
    if strong is not None and not strong[np.ix_(sel, sel)].any(1).all():
        return False
    return _connected(sub)


def _improve(sel: list[int], A: np.ndarray, strong: np.ndarray | None, target: int, rng: np.random.Generator,
             tries: int = 60) -> tuple[list[int], int]:
    """Swap frames in and out to bring the edge count nearer ``target``, keeping the selection valid."""
    F = len(A)
    sel = list(sel)
    edges = int(A[np.ix_(sel, sel)].sum() // 2)
    gap = abs(edges - target)
    mask = np.zeros(F, dtype=bool)
    mask[sel] = True
    out_pool = np.flatnonzero(~mask)
    if len(out_pool) == 0:
        return sel, gap
    for _ in range(tries):
        if gap == 0:
            break
        k = int(rng.integers(len(sel)))
        c = int(out_pool[int(rng.integers(len(out_pool)))])
        rest = sel[:k] + sel[k + 1:]
        new_edges = edges - int(A[sel[k], rest].sum()) + int(A[c, rest].sum())
        if abs(new_edges - target) >= gap:
            continue
        cand = rest + [c]
        if _valid(cand, A, strong):
            out_pool[out_pool == c] = sel[k]
            sel, edges, gap = cand, new_edges, abs(new_edges - target)
    return sel, gap


def _connected(adj: np.ndarray) -> bool:
    """Whether the (n, n) boolean adjacency is connected (repeated squaring of the reachability matrix)."""
    n = len(adj)
    reach = (adj | np.eye(n, dtype=bool)).astype(np.uint8)
    for _ in range(max(1, int(math.ceil(math.log2(max(n, 2)))))):
        reach = ((reach @ reach) > 0).astype(np.uint8)
    return bool(reach[0].all())


# ------------------------------------------------------------------------------------------- keypoints and 5-point


def _observations(scene: Scene, fr: _Frame, K: np.ndarray, kp: KeypointParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    seen, uv = visible_points(scene, fr.view, fr.R, fr.t, K)
    seen &= rng.random(len(seen)) < kp.repeatability
    return seen, uv + rng.normal(0.0, kp.noise_px, uv.shape)


def _inside(uv: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, 2) points, (L, 4) boxes -> (P, L) bool."""
    return ((uv[:, 0:1] >= boxes[None, :, 0]) & (uv[:, 0:1] <= boxes[None, :, 2]) &
            (uv[:, 1:2] >= boxes[None, :, 1]) & (uv[:, 1:2] <= boxes[None, :, 3]))


def _correspondences(scene: Scene, fa: _Frame, fb: _Frame, oa, ob, pairs: np.ndarray, kp: KeypointParams,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Keypoint matches inside the matched box pairs: (M, 2) pixels in a, (M, 2) in b, and counts."""
    seen_a, uv_a = oa
    seen_b, uv_b = ob
    ba = fa.det.xyxy[pairs[:, 0]]
    bb = fb.det.xyxy[pairs[:, 1]]
    both = np.flatnonzero(seen_a & seen_b)
    counts = {"twin_keypoints": 0, "outlier_keypoints": 0, "false_keypoints": 0}
    if len(both):
        inside = _inside(uv_a[both], ba) & _inside(uv_b[both], bb)  # (Pb, L)
        hit = inside.any(1)
        idx = both[hit]
        box_of = np.argmax(inside[hit], axis=1)
    else:
        idx = np.zeros(0, np.int64)
        box_of = np.zeros(0, np.int64)
    xa, xb = [uv_a[idx]], [uv_b[idx]]
    owner_box = [box_of]
    # look-alike points: a box pair joining two members of one cluster matches their shared texture
    N = scene.num_entities
    ka, kb = fa.det.key[pairs[:, 0]], fb.det.key[pairs[:, 1]]
    for l in range(len(pairs)):
        ea, eb = int(ka[l]), int(kb[l])
        if ea == eb or not (0 <= ea < N and 0 <= eb < N):
            continue
        if scene.cluster[ea] < 0 or scene.cluster[ea] != scene.cluster[eb]:
            continue
        sa, na = scene.entity_points[ea]
        sb, nb = scene.entity_points[eb]
        m = min(na, nb)
        if m == 0:
            continue
        pa_ = np.arange(sa, sa + m)
        pb_ = np.arange(sb, sb + m)
        ok = seen_a[pa_] & seen_b[pb_] & _inside(uv_a[pa_], ba[l:l + 1])[:, 0] & _inside(uv_b[pb_], bb[l:l + 1])[:, 0]
        ok &= rng.random(m) < kp.twin_rate
        if ok.any():
            xa.append(uv_a[pa_[ok]])
            xb.append(uv_b[pb_[ok]])
            owner_box.append(np.full(int(ok.sum()), l))
            counts["twin_keypoints"] += int(ok.sum())
    # appearance matches: SuperGlue also pairs up a few points of the two boxes that are not the same 3D
    # point (similar texture); in a box pair that shares little, these are all there is
    if kp.false_rate > 0:
        in_a = _inside(uv_a, ba) & seen_a[:, None]  # (P, L)
        in_b = _inside(uv_b, bb) & seen_b[:, None]
        na, nb = in_a.sum(0), in_b.sum(0)
        k = np.where((na > 0) & (nb > 0), rng.poisson(kp.false_rate, len(pairs)), 0)
        for l in np.flatnonzero(k > 0):
            ia_, ib_ = np.flatnonzero(in_a[:, l]), np.flatnonzero(in_b[:, l])
            m = int(k[l])
            xa.append(uv_a[ia_[rng.integers(0, len(ia_), m)]])
            xb.append(uv_b[ib_[rng.integers(0, len(ib_), m)]])
            owner_box.append(np.full(m, l))
            counts["false_keypoints"] = counts.get("false_keypoints", 0) + m
    xa = np.concatenate(xa)
    xb = np.concatenate(xb).copy()
    owner_box = np.concatenate(owner_box)
    M = len(xa)
    if M:
        rate = np.clip(kp.outlier_rate + rng.normal(0.0, kp.outlier_spread, len(pairs)), 0.02, 0.85)  # per box pair
        out = np.flatnonzero(rng.random(M) < rate[owner_box])
        if len(out):
            seen_idx = np.flatnonzero(seen_b)
            in_b = _inside(uv_b[seen_idx], bb) if len(seen_idx) else np.zeros((0, len(pairs)), bool)
            # candidates per box pair: the seen points inside the partner box, flattened with offsets
            cols, rows = np.nonzero(in_b.T)
            n_per = np.bincount(cols, minlength=len(pairs))
            first = np.r_[0, np.cumsum(n_per)[:-1]]
            l = owner_box[out].copy()
            # some matches leave their box pair: SuperGlue matched them to a point of another matched box
            cross = rng.random(len(out)) < kp.cross_share
            l[cross] = rng.integers(0, len(pairs), int(cross.sum()))
            box = bb[l]
            anywhere = box[:, :2] + rng.random((len(out), 2)) * (box[:, 2:] - box[:, :2])
            pick = first[l] + np.floor(rng.random(len(out)) * np.maximum(n_per[l], 1)).astype(np.int64)
            structured = (n_per[l] > 1) & (rng.random(len(out)) < kp.structured_share)
            other = uv_b[seen_idx[rows[np.minimum(pick, max(len(rows) - 1, 0))]]] if len(rows) else anywhere
            xb[out] = np.where(structured[:, None], other, anywhere)
            counts["outlier_keypoints"] = int(len(out))
    return xa, xb, counts


def _ransac_params(sp: SolverParams, seed: int, n: int, budget: int) -> "cv2.UsacParams":
    p = cv2.UsacParams()
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = cv2.SCORE_METHOD_RANSAC
    p.loMethod = cv2.LOCAL_OPTIM_NULL
    p.final_polisher = cv2.NONE_POLISHER
    # with few points the distinct 5-point samples are few: drawing 1.5 times their number covers most
    p.maxIterations = int(min(budget, max(10, 1.5 * math.comb(n, 5))))
    p.confidence = float(sp.confidence)
    p.threshold = float(sp.threshold_px)
    p.randomGeneratorState = int(seed) & 0x7FFFFFFF
    p.isParallel = False
    return p


def five_point(xa: np.ndarray, xb: np.ndarray, K: np.ndarray, sp: SolverParams, seed: int,
               max_iters: int | None = None) -> tuple[Rigid3 | None, int, str]:
    """5-point + RANSAC + cheirality on pixel correspondences: (cam2_from_cam1 or None, inliers, status).

    ``max_iters`` overrides the upper end of ``sp.max_iters``.
    """
    budget = int(max_iters if max_iters is not None else sp.max_iters[1])
    if len(xa) < 5:
        return None, 0, "too_few_points"
    f = 0.5 * (K[0, 0] + K[1, 1])
    c = K[:2, 2]
    if sp.method == "magsac":
        cfg = TwoViewConfig(method="magsac", threshold_px=sp.threshold_px, confidence=sp.confidence, max_iters=budget)
        sol = solve_essential((xa - c) / f, (xb - c) / f, f, cfg, seed)
        if sol is None:
            return None, 0, "ransac_failed"
        pose, _E, inl = sol
        return pose, int(inl.sum()), "ok"
    p1 = np.ascontiguousarray(xa, dtype=np.float64)
    p2 = np.ascontiguousarray(xb, dtype=np.float64)
    Kf = np.array([[f, 0.0, c[0]], [0.0, f, c[1]], [0.0, 0.0, 1.0]])
    try:
        E, mask = cv2.findEssentialMat(p1, p2, Kf, Kf, None, None, _ransac_params(sp, seed, len(p1), budget))
    except cv2.error:
        return None, 0, "ransac_failed"
    if E is None or mask is None or E.shape[0] < 3:
        return None, 0, "ransac_failed"
    best = None
    for k in range(E.shape[0] // 3):
        n, R, t, _m = cv2.recoverPose(E[3 * k:3 * k + 3], p1, p2, Kf, mask=mask.copy())
        if best is None or n > best[0]:
            best = (n, R, t)
    n, R, t = best
    t = np.asarray(t, float).reshape(3)
    if n < 1 or not np.all(np.isfinite(R)) or np.linalg.norm(t) < 1e-12:
        return None, int(n), "ransac_failed"
    return Rigid3(np.asarray(R, float), t / np.linalg.norm(t)), int(n), "ok"


# ------------------------------------------------------------------------------------------- graphs


@dataclass
class _Bank:
    """A scene, its pool of rendered frames with their boxes, and the oracle's matches of every pool pair."""

    p: GraphParams  # the scene-level fields hold; the graph-level ones are redrawn per graph
    scene: Scene
    K: np.ndarray
    frames: list[_Frame]
    pool: object  # PoolMatches
    adj: np.ndarray
    common: np.ndarray  # (F, F) texture points seen by both frames (before keypoint detection)
    tag: str  # names the scene in image paths


def _make_bank(rng: np.random.Generator, cfg: SynthConfig, p: GraphParams, tag: str) -> _Bank:
    K = np.array([[p.focal, 0.0, p.principal[0]], [0.0, p.focal, p.principal[1]], [0.0, 0.0, 1.0]])
    scene = make_scene(p.family, rng, p.scene)
    frames = _pool(scene, cfg, p, K, rng)
    pool = match_pool([f.det for f in frames], p.match, rng)
    seen = np.array([visible_points(scene, f.view, f.R, f.t, K)[0] for f in frames], dtype=np.float32).reshape(len(frames), -1)
    common = (seen @ seen.T).astype(np.int64)
    return _Bank(p, scene, K, frames, pool, pool.counts >= cfg.min_box_matches, common, tag)


_BANKS: dict[tuple, _Bank] = {}  # per process: the scenes of the last few graph indices


def _shared_bank(seed: int, split: str, scene_index: int, cfg: SynthConfig) -> _Bank:
    """The scene shared by graphs ``scene_index * graphs_per_scene ...`` (deterministic, cached per process)."""
    key = (int(seed), split, int(scene_index), cfg)
    bank = _BANKS.get(key)
    if bank is None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, SPLIT_CODES.get(split, 3), int(scene_index), 7]))
        bank = _make_bank(rng, cfg, sample_params(rng, cfg), f"scene-{split}-{scene_index:06d}")
        while len(_BANKS) >= 2:
            _BANKS.pop(next(iter(_BANKS)))
        _BANKS[key] = bank
    return bank


def _choose(bank: _Bank, p: GraphParams, cfg: SynthConfig, rng: np.random.Generator) -> list[int] | None:
    sel = _select(bank.adj, cfg.num_cameras, p.target_edges, rng, strength=bank.common, min_strong=cfg.min_shared_points)
    if sel is None or (cfg.single_component and not _connected(bank.adj[np.ix_(sel, sel)])):
        return None
    return sel


def generate_graph(index: int, seed: int = 0, split: str = "train", cfg: SynthConfig = SynthConfig()) -> PoserGraph:
    """Graph ``index`` of ``split`` (deterministic in ``(seed, split, index, cfg)``).

    With ``cfg.graphs_per_scene = G > 1`` graphs ``G s .. G s + G - 1`` share scene ``s`` (its layout, texture,
    trajectories, boxes: as 7-Scenes' graphs share scenes and frames) and differ in their cameras, keypoints,
    5-point draws and edge-count target; a graph whose shared scene cannot give it a valid camera set lays
    out scenes of its own.
    """
    rng = np.random.default_rng(graph_seed(seed, split, index))
    n = cfg.num_cameras
    chosen, bank, p = None, None, None
    attempts = 0
    if cfg.graphs_per_scene > 1:
        bank = _shared_bank(seed, split, index // cfg.graphs_per_scene, cfg)
        p = dataclasses.replace(bank.p, **_graph_level(rng, cfg, bank.p.regime))
        chosen = _choose(bank, p, cfg, rng)
        attempts = 1
    if chosen is None:
        p = sample_params(rng, cfg)
        for attempts in range(attempts + 1, attempts + cfg.max_attempts + 1):
            if attempts % 5 == 0:  # this draw of the parameters may not allow the graph: draw them again
                p = sample_params(rng, cfg)
            bank = _make_bank(rng, cfg, p, f"scene-{split}-g{index:06d}-{attempts}")
            chosen = _choose(bank, p, cfg, rng)
            if chosen is not None:
                break
    if chosen is None:
        raise RuntimeError(f"graph {index}: no connected {n}-camera graph in {cfg.max_attempts} scenes")
    scene, frames, pool, K = bank.scene, bank.frames, bank.pool, bank.K
    W, H = cfg.image_size
    order = [chosen[k] for k in rng.permutation(n)]  # JSON camera order, unrelated to time
    fr = [frames[k] for k in order]
    cameras, dets, seqs = [], [], []
    for k, f in enumerate(fr):
        frame_no = int(round(f.time * 30.0))
        cid = f"{f.traj + 1}-{frame_no}"  # sequence-frame
        path = f"synth/{p.family}/{bank.tag}/seq-{f.traj + 1:02d}/frame-{frame_no:06d}.color.png"
        cameras.append(PoserCamera(cid, f.world_from_cam, K.copy(), W, H, path))
        dets.append(f.det.xyxy)
        seqs.append(f.traj + 1)
    obs = [_observations(scene, f, K, p.keypoints, rng) for f in fr]
    cov = np.zeros((n, n), dtype=np.int64)
    edges: list[PoserEdge] = []
    for i in range(n):
        for j in range(i + 1, n):
            a, b = order[i], order[j]
            if pool.counts[a, b] < cfg.min_box_matches:
                continue
            lo, hi = min(a, b), max(a, b)
            pr, wr = finalize_pair(pool, lo, hi, frames[lo].det, frames[hi].det, p.match, rng)
            if len(pr) < cfg.min_box_matches:  # a spurious match found no free box (rare)
                continue
            pairs = pr if a < b else pr[:, ::-1].copy()
            if a > b:
                o = np.argsort(pairs[:, 0], kind="stable")
                pairs, wr = pairs[o], wr[o]
            cov[i, j] = cov[j, i] = 1
            edges.append(_edge(scene, fr[i], fr[j], obs[i], obs[j], i, j, pairs, wr, K, p, cfg, rng))
    meta = {
        "generator": "prago synth", "family": p.family, "regime": p.regime, "split": split, "index": int(index),
        "scene": bank.tag, "box_style": p.boxes.kind, "target_edges": p.target_edges, "attempts": attempts,
        "params": _rounded(dataclasses.asdict(p)),
    }
    return PoserGraph(cameras=cameras, detections=dets, covisibility=cov, edges=edges, detection_seq=seqs,
                      origin={"file": f"synth/{p.family}/{bank.tag}", "id": int(index)}, meta=meta)


def _edge(scene, fa, fb, oa, ob, i, j, pairs, wrong, K, p: GraphParams, cfg: SynthConfig, rng) -> PoserEdge:
    gt = relative_from_c2w(fa.world_from_cam, fb.world_from_cam)
    xa, xb, counts = _correspondences(scene, fa, fb, oa, ob, pairs, p.keypoints, rng)
    seed_f, seed_b = int(rng.integers(1 << 31)), int(rng.integers(1 << 31))
    lo, hi = p.solver.max_iters
    budget = int(rng.integers(lo, hi + 1))
    est, status = {}, {}
    support: dict = {"num_matched_boxes": int(len(pairs)), "num_keypoints": int(len(xa))}
    if len(xa) >= cfg.min_keypoints:
        pose, n_inl, st = five_point(xa, xb, K, p.solver, seed_f, budget)
    else:
        pose, n_inl, st = None, 0, "too_few_points"
    status["feature_5pt"] = st
    support["num_inliers"] = n_inl
    support["inlier_ratio"] = round(n_inl / len(xa), 4) if len(xa) else 0.0
    if pose is not None:
        est["feature_5pt"] = pose
        f = K[0, 0]
        c = K[:2, 2]
        ang = triangulation_angles_deg(pose, (xa - c) / f, (xb - c) / f)
        support["median_tri_angle_deg"] = float(np.median(ang)) if len(ang) else 0.0
    ca = 0.5 * (fa.det.xyxy[pairs[:, 0], :2] + fa.det.xyxy[pairs[:, 0], 2:])
    cb = 0.5 * (fb.det.xyxy[pairs[:, 1], :2] + fb.det.xyxy[pairs[:, 1], 2:])
    bpose, b_inl, bst = five_point(ca, cb, K, p.solver, seed_b, budget)
    status["bb_centre_5pt"] = bst
    support["bb_num_inliers"] = b_inl
    if bpose is not None:
        est["bb_centre_5pt"] = bpose
    truth = {"wrong_box_matches": int(wrong.sum()), **counts}
    return PoserEdge(i=i, j=j, pairs=pairs, ground_truth=gt, estimates=est, support=support, status=status, truth=truth)


def _rounded(d):
    if isinstance(d, dict):
        return {k: _rounded(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_rounded(v) for v in d]
    if isinstance(d, float):
        return float(f"{d:.4g}")
    return d


# ------------------------------------------------------------------------------------------- many graphs


def _init_worker() -> None:
    cv2.setNumThreads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _work(args: tuple[int, int, str, SynthConfig]) -> PoserGraph:
    index, seed, split, cfg = args
    return generate_graph(index, seed, split, cfg)


def generate_graphs(
    num: int,
    seed: int = 0,
    split: str = "train",
    cfg: SynthConfig = SynthConfig(),
    workers: int = 1,
    start: int = 0,
    progress: Callable[[str, int, int], None] | None = None,
) -> Iterator[PoserGraph]:
    """Graphs ``start .. start + num - 1`` of ``split``, in order, from ``workers`` processes.

    Each graph depends only on its own seed (:func:`graph_seed`), so the output does not depend on
    ``workers``. ``progress("graphs", done, total)`` is called after each graph.
    """
    todo = [(start + k, seed, split, cfg) for k in range(num)]
    if workers <= 1 or num <= 1:
        cv2_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            for k, a in enumerate(todo):
                yield _work(a)
                if progress:
                    progress("graphs", k + 1, num)
        finally:
            cv2.setNumThreads(cv2_threads)
        return
    # spawned, not forked: a forked worker inherits the parent's Python signal handlers (the CLI's SIGTERM handler,
    # once a command ran in this process), so the pool's SIGTERM at its end raised in the worker instead of ending
    # it, and the test suite hung there; the same start method as the lab's real graphs and prago detect
    ctx = mp.get_context("spawn")
    G = max(1, cfg.graphs_per_scene)
    chunk = G * max(1, min(4, num // (workers * 8 * G)))  # whole scenes per task: each worker lays a scene out once
    with ctx.Pool(processes=workers, initializer=_init_worker) as pool:
        for k, g in enumerate(pool.imap(_work, todo, chunksize=chunk)):
            yield g
            if progress:
                progress("graphs", k + 1, num)
