"""``prago run`` as a composition of the stages; returns data, writes nothing.

images + boxes + intrinsics -> features -> matches -> box association and 5-point per pair ->
view graph -> per connected component: rotation averaging -> BATA -> tracks and triangulation
[-> bundle adjustment] -> :class:`~prago_cli.types.RunResult`.

Progress is reported through ``progress(stage, done, total)``; nothing here prints.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from prago_cli import __version__
from prago_cli.config import RunConfig
from prago_cli.errors import InputError, NoReconstructionError
from prago_cli.features import extract_features, match_all_pairs, match_upgraded_pairs, upgrade_features
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.boxes import load_boxes
from prago_cli.io.cameras import resolve_cameras
from prago_cli.io.images import list_images
from prago_cli.rotation_averaging import arrange_parts, average_rotations
from prago_cli.translation_averaging import average_translations, edge_directions, refine_positions_with_points, weakly_constrained
from prago_cli.triangulation import build_tracks, triangulate_tracks, verify_matches_with_poses
from prago_cli.two_view import estimate_all_pairs, normalise_keypoints, translation_given_rotation
from prago_cli.types import CameraSpec, ImageBoxes, ImageFeatures, ImageInfo, ModelResult, PairGeometry, RunResult
from prago_cli.view_graph import _UnionFind, build_view_graph, edge_arrays, pairs_between_parts

Progress = Callable[[str, int, int], None]


def versions() -> dict[str, str]:
    """Versions of prago and its dependencies (from package metadata: importing torch costs 1.4 s)."""
    from importlib import metadata

    out = {"prago": __version__}
    for dist in ("numpy", "scipy", "opencv-contrib-python-headless", "pycolmap", "torch", "click", "rich"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _peak_rss_mb() -> float | None:
    """This process's peak resident set size so far (MB), where the platform reports it."""
    try:
        import resource
    except ImportError:  # not on POSIX
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0  # bytes on macOS, KiB on Linux


class _Timer:
    def __init__(self, progress: Progress | None):
        self.timings: dict[str, float] = {}
        self.peak_rss_mb: dict[str, float] = {}  # the process's peak so far, at the end of each stage
        self.progress = progress

    def stage(self, name: str):
        timer = self

        class _Ctx:
            def __enter__(self):
                self.t0 = time.perf_counter()
                if timer.progress:
                    timer.progress(name, 0, 0)

            def __exit__(self, *exc):
                timer.timings[name] = timer.timings.get(name, 0.0) + time.perf_counter() - self.t0
                peak = _peak_rss_mb()
                if peak is not None:
                    timer.peak_rss_mb[name] = peak

        return _Ctx()


def _solid_parts(component: list[int], edges: list[tuple[int, int]], attach: set[tuple[int, int]]) -> list[list[int]]:
    """Parts of the component that solid (non-attach) edges hold together, largest first."""
    return sorted(_components_of(component, [e for e in edges if e not in attach]), key=lambda c: (-len(c), c[0]))


def _components_of(nodes: list[int], edges: list[tuple[int, int]]) -> list[list[int]]:
    local = {g: k for k, g in enumerate(nodes)}
    uf = _UnionFind(len(nodes))
    for a, b in edges:
        uf.union(local[a], local[b])
    groups: dict[int, list[int]] = {}
    for g in nodes:
        groups.setdefault(uf.find(local[g]), []).append(g)
    return list(groups.values())


def _pair_matches_explained(i: int, j: int, m: np.ndarray, R_ij: np.ndarray, normalised, cameras, cfg: RunConfig) -> int:
    """Putative matches ``m`` of pair (i, j) that some translation explains with ``R_ij`` fixed (2-point RANSAC,
    :func:`translation_given_rotation`, twice the 5-point threshold)."""
    focal = 0.5 * (cameras[i].mean_focal + cameras[j].mean_focal)
    _, inl = translation_given_rotation(normalised[i][m[:, 0]], normalised[j][m[:, 1]], R_ij, focal,
                                        cfg.two_view.threshold_px * 2.0, seed=cfg.seed + i * 131 + j)
    return int(inl.sum())


def _matches_explained_score(component, matches, normalised, cameras, cfg: RunConfig):
    """Score of candidate rotations: putative matches of all pairs of the component that some translation
    explains once the relative rotation is fixed (:func:`_pair_matches_explained`). Remembers what it
    scored (the averager scores its solutions, and the winner is scored again against the network's)."""
    local = {g: k for k, g in enumerate(component)}
    comp = set(component)
    todo = [(p, m) for p, m in sorted(matches.items()) if p[0] in comp and p[1] in comp and len(m) >= cfg.two_view.min_matches]
    seen: dict[bytes, float] = {}

    def score(R_abs: np.ndarray) -> float:
        key = np.ascontiguousarray(R_abs, dtype=np.float64).tobytes()
        if key not in seen:
            seen[key] = float(sum(_pair_matches_explained(i, j, m, R_abs[local[j]] @ R_abs[local[i]].T, normalised, cameras, cfg)
                                  for (i, j), m in todo))
        return seen[key]

    return score


def _check_refined(before, after, matches, normalised, cameras, cfg: RunConfig):
    """Keep a refined pose only where its rotation explains clearly more of the pair's putative matches
    (all of them, not only those in matched boxes: :func:`_pair_matches_explained`) than the 5-point
    rotation does (``cfg.networks.margin``). The boxes cannot outvote the image evidence.
    Returns (pairs, number of refined poses rejected)."""
    out = dict(after)
    rejected = 0
    for p, g in after.items():
        old = before[p]
        if g is old or old.cam2_from_cam1 is None or g.cam2_from_cam1 is None:
            continue
        R_old, R_new = old.cam2_from_cam1.R, g.cam2_from_cam1.R
        if np.allclose(R_old, R_new, atol=1e-9) and np.allclose(old.cam2_from_cam1.t, g.cam2_from_cam1.t, atol=1e-9):
            continue
        m = matches.get(p)
        if (m is None or len(m) < cfg.two_view.min_matches
                or not _pair_matches_explained(*p, m, R_new, normalised, cameras, cfg)
                > cfg.networks.margin * _pair_matches_explained(*p, m, R_old, normalised, cameras, cfg)):
            out[p] = old
            rejected += 1
    return out, rejected


def triangulate_model(
    component: list[int],
    cam_from_world: dict[int, Rigid3],
    seed_matches: dict[tuple[int, int], np.ndarray],
    matches: dict[tuple[int, int], np.ndarray],
    cameras: list[CameraSpec],
    features: list[ImageFeatures],
    normalised: list[np.ndarray],
    cfg: RunConfig,
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray, int, int]:
    """Tracks and points of one model with its poses fixed.

    ``seed_matches`` (the pairs' verified inliers) always take part; with
    ``reverify_all_pairs`` the putative matches of every pair are re-verified against the poses too.
    Returns (points, tracks, reprojection errors, ambiguous tracks dropped, tracks built).
    """
    comp = set(component)
    track_matches = {p: m for p, m in seed_matches.items() if p[0] in comp and p[1] in comp}
    if cfg.triangulation.reverify_all_pairs:
        focals = [c.mean_focal for c in cameras]
        inside = {p: m for p, m in matches.items() if p[0] in comp and p[1] in comp}
        verified = verify_matches_with_poses(inside, normalised, cam_from_world, focals, cfg.triangulation.max_epipolar_error_px)
        for p, m in verified.items():
            track_matches[p] = np.unique(np.concatenate([track_matches[p], m]), axis=0) if p in track_matches else m
    tracks, ambiguous = build_tracks([len(f) for f in features], track_matches)
    xyz, kept, errors = triangulate_tracks(tracks, cameras, [f.keypoints for f in features], normalised, cam_from_world, cfg.triangulation)
    return xyz, kept, errors, ambiguous, len(tracks)


def reconstruct_component(
    component: list[int],
    edges: list[tuple[int, int]],
    attach_edges: list[tuple[int, int]],
    pairs: dict[tuple[int, int], PairGeometry],
    matches: dict[tuple[int, int], np.ndarray],
    cameras: list[CameraSpec],
    features: list[ImageFeatures],
    normalised: list[np.ndarray],
    cfg: RunConfig,
    timer: _Timer,
    nets: dict | None = None,
) -> ModelResult:
    """Rotation averaging, BATA and triangulation of one connected component (global image indices)."""
    n = len(component)
    comp = set(component)
    local = {g: k for k, g in enumerate(component)}
    # every verified pair of the component: robust averaging down-weights the wrong weak ones, and a
    # spanning tree with few cycles fixes rotations but leaves translations floppy
    graph_edges = [e for e in edges if e[0] in comp and e[1] in comp]
    cand = sorted(p for p, g in pairs.items() if g.status == "ok" and p[0] in comp and p[1] in comp)
    ra_edges = sorted(set(cand) | set(graph_edges)) if cfg.rotation.edges == "candidates" else graph_edges
    idx, R_rel, t_rel, w = edge_arrays(component, ra_edges, pairs)
    network_rotations: dict | None = None
    attach = set(attach_edges)
    # parts of the component that only attach-tier pairs (too few inliers for an edge) hold together
    parts = _solid_parts(component, graph_edges, attach)
    with timer.stage("rotation_averaging"):
        score = _matches_explained_score(component, matches, normalised, cameras, cfg)
        classical = cfg.rotation if cfg.rotation.method != "prago" else dataclasses.replace(cfg.rotation, method="irls")
        R_abs = average_rotations(n, idx, R_rel, w, classical, seed=cfg.seed, score=score)
        if cfg.rotation.method == "prago" and nets is not None and "rago" in nets and len(idx):
            from prago_cli.networks.apply import rago_rotations
            from prago_cli.networks.inputs import pair_features

            support = np.array([pair_features(pairs[e].num_inliers, pairs[e].num_used, len(pairs[e].box_matches), pairs[e].median_tri_angle_deg) for e in ra_edges])
            from prago_cli.networks.weights import trained_rago_iterations

            iterations = cfg.networks.rago_iterations or trained_rago_iterations(nets)
            R_net = rago_rotations(nets["rago"], n, idx, R_rel, support, R_abs, iterations)
            s_net, s_irls = score(R_net), score(R_abs)
            if len(parts) > 1 and cfg.networks.arrange_parts and np.isfinite(R_net).all():
                # between such parts the image matches cannot judge (the score counts a handful either
                # way): the network places the parts, IRLS keeps the rotations within each part
                R_abs = arrange_parts(R_abs, R_net, [[local[g] for g in part] for part in parts])
                network_rotations = {"used": True, "rule": "parts", "parts": len(parts), "matches_explained_parts": score(R_abs)}
            else:
                # the network's rotations replace IRLS's only when they explain clearly more putative matches
                # (the score that already chooses between IRLS's hypotheses; cfg.networks.margin): a learned
                # averager that moves a good solution is caught here, and ties keep the classical answer
                used = s_net > cfg.networks.margin * s_irls
                network_rotations = {"used": bool(used), "rule": "matches"}
                if used:
                    R_abs = R_net
            network_rotations.update(matches_explained_network=s_net, matches_explained_irls=s_irls)
    with timer.stage("translation_averaging"):
        # With the global rotations fixed, re-estimate every pair's translation direction (2-point
        # RANSAC on all its putative matches): a pair whose 5-point rotation was wrong gets a wrong t
        # from it, and pairs the 5-point solver could not verify still carry a direction.
        t_pairs, t_dirs, t_w, t_inliers = [], [], [], {}
        for (i, j), m in sorted(matches.items()):
            if i not in comp or j not in comp or len(m) < cfg.two_view.min_matches:
                continue
            R_ij = R_abs[local[j]] @ R_abs[local[i]].T
            focal = 0.5 * (cameras[i].mean_focal + cameras[j].mean_focal)
            t, inl = translation_given_rotation(normalised[i][m[:, 0]], normalised[j][m[:, 1]], R_ij, focal,
                                                cfg.two_view.threshold_px * 2.0, seed=cfg.seed + i * 131 + j)
            need = cfg.two_view.min_inliers if (i, j) not in attach else min(cfg.two_view.min_inliers, cfg.view_graph.attach_min_inliers)
            if t is None or inl.sum() < need:
                continue
            t_pairs.append((local[i], local[j]))
            t_dirs.append(t)
            t_w.append(float(inl.sum()))
            t_inliers[(i, j)] = m[inl]
        # a camera reached by no re-estimated direction keeps its view-graph edges' 5-point directions
        uf = _UnionFind(n)
        for a, b in t_pairs:
            uf.union(a, b)
        for e in graph_edges:
            a, b = local[e[0]], local[e[1]]
            if uf.union(a, b):
                t_pairs.append((a, b))
                t_dirs.append(pairs[e].cam2_from_cam1.t)
                t_w.append(float(pairs[e].num_inliers))
        t_idx = np.array(t_pairs, dtype=np.int64).reshape(-1, 2)
        v = edge_directions(R_abs, t_idx, np.array(t_dirs).reshape(-1, 3))
        centres = average_translations(n, t_idx, v, np.array(t_w), cfg.translation, seed=cfg.seed)
        positioned_with_points = False
        if cfg.positioning.enabled and n > 2:
            cand_tracks, _ = build_tracks([len(f) for f in features], t_inliers)
            local_tracks = [np.stack([[local[int(a)] for a in t[:, 0]], t[:, 1]], 1) for t in cand_tracks]
            bearings = []
            for g in component:
                x = np.c_[normalised[g], np.ones(len(normalised[g]))]
                bearings.append(x / np.linalg.norm(x, axis=1, keepdims=True))
            refined = refine_positions_with_points(R_abs, centres, local_tracks, bearings, t_idx, v, cfg.positioning)
            if refined is not None:
                centres, positioned_with_points = refined, True
    cam_from_world = {g: Rigid3(R_abs[k], -R_abs[k] @ centres[k]) for k, g in enumerate(component)}
    with timer.stage("triangulation"):
        seeds = {e: pairs[e].inlier_matches for e in graph_edges}
        seeds.update({e: m for e, m in t_inliers.items() if e not in seeds})
        xyz, kept, errors, ambiguous, num_tracks = triangulate_model(component, cam_from_world, seeds, matches, cameras, features, normalised, cfg)
    rgb = np.array([features[int(t[0, 0])].colors[int(t[0, 1])] for t in kept], dtype=np.uint8).reshape(-1, 3)
    stats = {
        "num_images": n,
        "num_edges": int(len(idx)),
        "num_translation_edges": int(len(t_idx)),
        "weakly_constrained_images": [component[k] for k in weakly_constrained(n, t_idx)],
        "positioned_with_points": positioned_with_points,
        "roughly_registered_images": sorted(k for part in parts[1:] for k in part),  # outside the largest part
        "num_tracks": num_tracks,
        "num_ambiguous_tracks": int(ambiguous),
        "num_points3D": int(len(xyz)),
        "mean_track_length": float(np.mean([len(t) for t in kept])) if kept else 0.0,
        "mean_reprojection_error_px": float(np.mean(errors)) if len(errors) else 0.0,
    }
    if network_rotations is not None:
        stats["rotation_network"] = network_rotations
    return ModelResult(
        image_ids=sorted(component), cam_from_world=cam_from_world, points_xyz=xyz, points_rgb=rgb,
        points_error=errors, tracks=kept, edges=list(ra_edges), stats=stats,
    )


def run(
    images_dir: Path,
    boxes_path: Path,
    cfg: RunConfig = RunConfig(),
    progress: Progress | None = None,
    preload=None,
) -> RunResult:
    """Reconstruct one COLMAP model per connected component of the view graph.

    ``preload``: the networks already loading (:func:`prago_cli.networks.worker.start_loading` with this
    ``cfg``'s settings); run closes it. Default: run starts it.

    Raises:
        InputError: bad images folder, boxes file or intrinsics (exit code 3).
        NoReconstructionError: valid inputs, but no component of two or more images (exit code 5).
    """
    t_start = time.perf_counter()
    if preload is None:
        from prago_cli.networks.worker import start_loading

        # importing torch (~1.4 s) and loading the scripted modules take longer than the networks run:
        # do both in the background, behind feature extraction and matching
        preload = start_loading(cfg.networks.refine, cfg.rotation.method, cfg.networks.weights_dir)
    try:
        return _run(images_dir, boxes_path, cfg, progress, preload, t_start)
    finally:
        if preload is not None:
            preload.close()


def _run(images_dir: Path, boxes_path: Path, cfg: RunConfig, progress: Progress | None, preload, t_start: float) -> RunResult:
    timer = _Timer(progress)
    warnings: list[str] = []
    with timer.stage("inputs"):
        images = list_images(Path(images_dir))
        boxes_by_index, box_warnings = load_boxes(Path(boxes_path), images, cfg.boxes)
        warnings += box_warnings
        cameras, cam_warnings = resolve_cameras(images, cfg.cameras)
        warnings += cam_warnings
    left_out: dict[str, str] = {}
    boxes: list[ImageBoxes] = []
    active: list[int] = []
    for k, im in enumerate(images):
        b = boxes_by_index.get(k)
        if b is None:
            left_out[im.name] = "not in the boxes file"
            boxes.append(ImageBoxes.empty())
        elif len(b) == 0:
            left_out[im.name] = "no boxes"
            boxes.append(b)
        else:
            boxes.append(b)
            active.append(k)
    if len(active) < 2:
        raise InputError(
            f"only {len(active)} of {len(images)} images have boxes; prago needs at least 2", path=boxes_path
        )
    with timer.stage("features"):
        feats_active = extract_features([images[k] for k in active], cfg.features, progress=progress)
    empty = ImageFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8))
    features = [empty] * len(images)
    for k, f in zip(active, feats_active):
        features[k] = f
    with timer.stage("matching"):
        pair_list = [(a, b) for ai, a in enumerate(active) for b in active[ai + 1 :]]
        matches = match_all_pairs(features, cfg.matching, pairs=pair_list, progress=progress)
    with timer.stage("two_view"):
        pairs = estimate_all_pairs(cameras, features, matches, boxes, cfg.two_view, cfg.box_association, cfg.num_threads, cfg.seed, progress)
    affine_pass = None
    if cfg.features.method == "auto":
        features, matches, pairs, affine_pass = _affine_pass(images, cameras, boxes, features, matches, pairs, active, cfg, timer, progress)
    with timer.stage("view_graph"):
        graph = build_view_graph(len(images), pairs, cfg.view_graph, active=active)
        for k, reason in graph.left_out.items():
            left_out[images[k].name] = reason
    counts = _counts(images, active, features, matches, pairs, graph)
    if affine_pass is not None:
        counts["affine_pass"] = affine_pass
    normalised = [normalise_keypoints(cameras[k], features[k].keypoints) if k in set(active) else np.zeros((0, 2)) for k in range(len(images))]
    nets, cfg, net_notes = _load_networks(cfg, len(active), preload)
    warnings += net_notes
    counts["networks"] = {"refine": cfg.networks.refine == "on", "rotation_averaging": cfg.rotation.method}
    if cfg.networks.refine == "on" and nets is not None:
        from prago_cli.networks.apply import refine_pairs

        with timer.stage("refinement"):
            selected = [p for c in graph.components for p, g in pairs.items()
                        if p[0] in c and p[1] in c and (g.status == "ok" or p in graph.edges)]
            refined, report = refine_pairs(nets["refine"], pairs, selected, cameras, boxes)
            pairs, report["rejected_by_matches"] = _check_refined(pairs, refined, matches, normalised, cameras, cfg)
        counts["refinement"] = report
    if not graph.components:
        raise NoReconstructionError(
            "the view graph has no edge: no image pair has "
            f"{cfg.box_association.min_box_matches}+ matched boxes and {cfg.two_view.min_inliers}+ 5-point inliers "
            f"({counts['num_pairs_with_box_matches']} of {counts['num_pairs']} pairs had enough matched boxes, "
            f"{counts['num_candidate_edges']} passed the 5-point check)",
            path=images_dir, stats=counts,
        )
    models: list[ModelResult] = []
    for comp in graph.components:
        models.append(reconstruct_component(comp, graph.edges, graph.attach_edges, pairs, matches, cameras, features, normalised, cfg, timer, nets))
    if cfg.bundle_adjust.enabled:
        with timer.stage("bundle_adjustment"):
            models, cameras = _bundle_adjust(models, images, cameras, features, pairs, matches, normalised, cfg)
    models.sort(key=lambda m: (-len(m.image_ids), m.image_ids[0]))
    for k, m in enumerate(models):
        rough = m.stats.get("roughly_registered_images") or []
        if rough:
            shown = ", ".join(images[g].name for g in rough[:4]) + (", ..." if len(rough) > 4 else "")
            warnings.append(
                f"model {k}: {len(rough)} of {len(m.image_ids)} images are held to the rest only by pairs with "
                f"{cfg.view_graph.attach_min_inliers}-{cfg.two_view.min_inliers - 1} 5-point inliers, so their poses are rough "
                f"({shown}; roughly_registered_images in prago_run.json; --attach-min-inliers 0 leaves them out)")
    counts["num_models"] = len(models)
    timer.timings.setdefault("refinement", 0.0)
    counts["num_registered_images"] = int(sum(len(m.image_ids) for m in models))
    timer.timings["total"] = time.perf_counter() - t_start
    counts["peak_rss_mb"] = {"process_after_stage": dict(timer.peak_rss_mb),
                             "networks_worker": preload.peak_rss_mb() if hasattr(preload, "peak_rss_mb") else None}
    if preload is not None:
        warnings += preload.notes  # e.g. the worker process failed and the networks ran here instead
    return RunResult(
        images=images, cameras=cameras, features=features, pairs=pairs, models=models, left_out=left_out,
        stats=counts, timings=timer.timings, config=cfg.to_dict(), warnings=warnings,
    )


def _better(new: PairGeometry, old: PairGeometry, strong_min_inliers: int) -> bool:
    """A pair's re-estimate replaces the first one when it is a candidate edge that the first is not, or has
    more inliers at the same status (a ``few_inliers`` pair can still attach cameras). A first estimate
    that is a strong edge (a weak single link, see :func:`_affine_pass`) is kept: SIFT's matches are the
    more precise, and the pass's other pairs between the parts now check it through cycles (replacing
    them measured worse: TUM median 0.67 against 0.56 degrees over the 20 subsets, seed 1)."""
    if old.status == "ok" and old.num_inliers >= strong_min_inliers:
        return False
    rank = {"ok": 2, "few_inliers": 1}
    return (rank.get(new.status, 0), new.num_inliers) > (rank.get(old.status, 0), old.num_inliers)


def _affine_pass(images, cameras, boxes, features, matches, pairs, active, cfg: RunConfig, timer: _Timer, progress):
    """``--features auto``: asift for the images of the pairs between the parts that SIFT's strong pairs
    leave apart, a single strong link of under ``affine_bridge_min_inliers`` inliers not counting
    (:func:`~prago_cli.view_graph.pairs_between_parts`; at most ``affine_max_pairs``, most
    putative matches first), those pairs re-matched and re-estimated, and each re-estimate kept where it is
    better supported (:func:`_better`). Returns (features, matches, pairs, what the pass did: for the stats)."""
    todo = pairs_between_parts(len(images), pairs, cfg.view_graph, active=active, bridge_min_inliers=cfg.features.affine_bridge_min_inliers)
    if not todo:
        return features, matches, pairs, {"pairs": 0, "images": 0, "pairs_improved": 0}
    todo = sorted(sorted(todo, key=lambda p: (-len(matches[p]), p))[: cfg.features.affine_max_pairs])
    upgraded = sorted({k for p in todo for k in p})
    with timer.stage("features"):
        ups = upgrade_features([images[k] for k in upgraded], [features[k] for k in upgraded], cfg.features, progress)
    features = list(features)
    for k, u in zip(upgraded, ups):
        features[k] = u.union  # SIFT keypoints first and unchanged: the other pairs' matches stay valid
    with timer.stage("matching"):
        new_matches = match_upgraded_pairs(dict(zip(upgraded, ups)), todo, cfg.matching, progress)
    with timer.stage("two_view"):
        new_pairs = estimate_all_pairs(cameras, features, new_matches, boxes, cfg.two_view, cfg.box_association, cfg.num_threads, cfg.seed, progress)
    matches, pairs = dict(matches), dict(pairs)
    improved = 0
    for p in todo:
        if _better(new_pairs[p], pairs[p], cfg.view_graph.strong_min_inliers):
            matches[p], pairs[p] = new_matches[p], new_pairs[p]
            improved += 1
    return features, matches, pairs, {"pairs": len(todo), "images": len(upgraded), "pairs_improved": improved}


def _bundle_adjust(models, images, cameras, features, pairs, matches, normalised, cfg: RunConfig):
    """BA, then re-triangulate all pairs with the refined poses (as a global mapper does), then BA again."""
    from prago_cli.bundle_adjustment import bundle_adjust_model

    out = []
    for m in models:
        for r in range(max(1, cfg.bundle_adjust.retriangulation_rounds + 1)):
            m, cameras = bundle_adjust_model(m, images, cameras, features, cfg.bundle_adjust)
            if r == cfg.bundle_adjust.retriangulation_rounds:
                break
            seeds = {e: pairs[e].inlier_matches for e in m.edges if e in pairs}
            xyz, kept, errors, _, _ = triangulate_model(m.image_ids, m.cam_from_world, seeds, matches, cameras, features, normalised, cfg)
            rgb = np.array([features[int(t[0, 0])].colors[int(t[0, 1])] for t in kept], dtype=np.uint8).reshape(-1, 3)
            m = ModelResult(m.image_ids, m.cam_from_world, xyz, rgb, errors, kept, m.edges, dict(m.stats))
        out.append(m)
    return out, cameras


def _load_networks(cfg: RunConfig, num_images: int, preload=None) -> tuple[dict | None, RunConfig, list[str]]:
    """Resolve ``auto`` settings: the networks are the default whenever their weights load.

    An explicit request (``--refine``, ``--rotation-averaging prago``) with missing weights, or corrupt
    weights in any case, raises :class:`~prago_cli.errors.WeightsError`; with ``auto`` and no weights
    installed at all, the classical path runs and a warning says so. ``preload`` (a
    :func:`~prago_cli.networks.worker.start_loading` handle) holds the modules loaded in the background
    for the same folder, if any.
    """
    want_refine = cfg.networks.refine in ("auto", "on")
    want_rago = cfg.rotation.method in ("auto", "prago")
    notes: list[str] = []
    nets = None
    if (want_refine or want_rago) and num_images > cfg.networks.max_cameras:
        notes.append(f"{num_images} images is more than the networks take ({cfg.networks.max_cameras}): classical path")
        want_refine = want_rago = False
    if want_refine or want_rago:
        from prago_cli.networks.weights import load_modules
        from prago_cli.networks.worker import weights_folder

        folder = weights_folder(cfg.networks.weights_dir)
        explicit = cfg.networks.refine == "on" or cfg.rotation.method == "prago"
        if folder is None and not explicit:
            notes.append("no network weights installed: classical refinement-free path (prago info shows where weights are looked for)")
            want_refine = want_rago = False
        elif preload is not None and preload.folder == folder:
            nets = preload.result()
        else:
            nets = load_modules(folder)
    cfg = cfg.replace(
        networks={"refine": "on" if want_refine and nets is not None else "off"},
        rotation={"method": "prago" if want_rago and nets is not None else ("irls" if cfg.rotation.method in ("auto", "prago") else cfg.rotation.method)},
    )
    return nets, cfg, notes


def _counts(images: list[ImageInfo], active: list[int], features, matches, pairs, graph) -> dict:
    return {
        "num_images": len(images),
        "num_images_with_boxes": len(active),
        "num_keypoints_mean": float(np.mean([len(features[k]) for k in active])) if active else 0.0,
        "num_pairs": len(matches),
        "num_pairs_with_box_matches": int(sum(1 for g in pairs.values() if g.status != "few_boxes")),
        "num_candidate_edges": int(sum(1 for g in pairs.values() if g.status == "ok")),
        "num_edges": len(graph.edges),
        "num_weak_edges": len(graph.weak_edges),
        "num_attach_edges": len(graph.attach_edges),
        "num_components": len(graph.components),
        "pair_status": {s: int(sum(1 for g in pairs.values() if g.status == s)) for s in sorted({g.status for g in pairs.values()})},
    }
