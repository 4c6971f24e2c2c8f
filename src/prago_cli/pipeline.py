"""``prago run`` as a composition of the stages; returns data, writes nothing.

images + boxes + intrinsics -> features -> matches -> box association and 5-point per pair ->
view graph -> per connected component: rotation averaging -> BATA -> tracks and triangulation
[-> bundle adjustment] -> :class:`~prago_cli.types.RunResult`.

Progress is reported through ``progress(stage, done, total)``; nothing here prints.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from concurrent.futures import ThreadPoolExecutor
import time
from pathlib import Path
from typing import Callable

import numpy as np

from prago_cli import __version__
from prago_cli.config import RunConfig
from prago_cli.errors import InputError, NoReconstructionError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.boxes import load_boxes
from prago_cli.io.cameras import resolve_cameras
from prago_cli.io.images import check_image_file, list_images
from prago_cli.networks.guard import check_refined, choose_rotations, consult_decision, resolve_networks, skip_networks
from prago_cli.networks.weights import CONFIDENCE_FILE, EDGES_FILE
from prago_cli.stages.edge_reliability import choose_alternatives, judge_pairs, pair_features
from prago_cli.stages.edge_reliability import predict as edge_probabilities
from prago_cli.stages.features import extract_features, match_all_pairs, match_upgraded_pairs, upgrade_features
from prago_cli.stages.confidence import (CONFIDENCE_WARN_BELOW, SUPPORT_COLUMNS, ConfidenceInputs, ConfidenceParams, confidence_inputs, load_params,
                                        predict)
from prago_cli.stages.pairs import select_pairs
from prago_cli.stages.planar import resolve_planar_pairs
from prago_cli.stages.rotation_averaging import average_rotations, matches_explained_score
from prago_cli.stages.translation_averaging import position_cameras, weakly_constrained
from prago_cli.stages.triangulation import build_tracks, triangulate_tracks, verify_matches_with_poses
from prago_cli.stages.two_view import alternative_poses, config_for_images, estimate_all_pairs, normalise_keypoints, without_probe
from prago_cli.stages.view_graph import ViewGraph, build_view_graph, components_of, edge_arrays, pairs_between_parts
from prago_cli.types import CameraSpec, Evidence, ImageBoxes, ImageFeatures, ImageInfo, ModelResult, PairGeometry, RunResult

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

    def counts(self, name: str) -> Callable[[int, int], None] | None:
        """``progress(done, total)`` reporting for stage ``name`` (None without a progress callback)."""
        if self.progress is None:
            return None
        return lambda done, total: self.progress(name, done, total)


def _solid_parts(component: list[int], edges: list[tuple[int, int]], attach: set[tuple[int, int]]) -> list[list[int]]:
    """Parts of the component that solid (non-attach) edges hold together, largest first."""
    return sorted(components_of(component, [e for e in edges if e not in attach]), key=lambda c: (-len(c), c[0]))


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


def _component_rotations(component, graph_edges, attach, ev: Evidence, cfg: RunConfig, nets, progress=None):
    """Rotation averaging of one component, the averaging network consulted where it runs.

    Returns (rotations in component order, the edges averaged, their (E, 2) local indices, their relative
    rotations (E, 3, 3), the parts that solid edges hold together, the network's decision or None)."""
    comp = set(component)
    local = {g: k for k, g in enumerate(component)}
    cand = sorted(p for p, g in ev.pairs.items() if g.status == "ok" and p[0] in comp and p[1] in comp)
    # every verified pair of the component: robust averaging down-weights the wrong weak ones, and a
    # spanning tree with few cycles fixes rotations but leaves translations floppy
    ra_edges = sorted(set(cand) | set(graph_edges)) if cfg.rotation.edges == "candidates" else graph_edges
    idx, R_rel, _t_rel, w = edge_arrays(component, ra_edges, ev.pairs)
    # parts of the component that only attach-tier pairs (too few inliers for an edge) hold together
    parts = _solid_parts(component, graph_edges, attach)
    score = matches_explained_score(component, ev.matches, ev.normalised, ev.cameras, cfg.two_view, cfg.seed)
    classical = cfg.rotation if cfg.rotation.method != "prago" else dataclasses.replace(cfg.rotation, method="irls")
    R_abs = average_rotations(len(component), idx, R_rel, w, classical, seed=cfg.seed, score=score, progress=progress)
    decision = None
    if cfg.rotation.method == "prago" and nets is not None and "rago" in nets and len(idx):
        local_parts = [[local[g] for g in part] for part in parts]
        R_abs, decision = choose_rotations(R_abs, nets, idx, R_rel, [ev.pairs[e] for e in ra_edges], local_parts, score, cfg)
    return R_abs, ra_edges, idx, R_rel, parts, decision


@dataclasses.dataclass
class ComponentPoses:
    """One component's poses before triangulation, and what the confidence is computed from."""

    cam_from_world: dict[int, Rigid3]  # per global image index
    positions: object  # translation_averaging.Positions (local indices)
    edges: list[tuple[int, int]]  # the pairs the rotation averaging used (global)
    parts: list[list[int]]  # parts that solid edges hold together, largest first (global)
    weakly_constrained: list[int]  # local indices
    rotation_decision: dict | None
    confidence_raw: dict = dataclasses.field(default_factory=dict)  # confidence_inputs' arguments (prago graphs records them)
    _inputs: ConfidenceInputs | None = dataclasses.field(default=None, repr=False)

    @property
    def confidence_inputs(self) -> ConfidenceInputs:
        """The confidence's inputs, computed on first use: a run without the confidence does not pay for them
        (their averaging starts cost tens of milliseconds on 8 images, about a second on 300)."""
        if self._inputs is None:
            self._inputs = confidence_inputs(**self.confidence_raw)
        return self._inputs


def pose_component(component: list[int], graph: ViewGraph, ev: Evidence, cfg: RunConfig, timer: _Timer, nets: dict | None = None) -> ComponentPoses:
    """Rotation averaging, translation averaging (with positioning) and the confidence inputs of one
    connected component (global image indices)."""
    comp = set(component)
    graph_edges = [e for e in graph.edges if e[0] in comp and e[1] in comp]
    attach = set(graph.attach_edges)
    with timer.stage("rotation_averaging"):
        R_abs, ra_edges, idx, R_rel, parts, decision = _component_rotations(component, graph_edges, attach, ev, cfg, nets,
                                                                            timer.counts("rotation_averaging"))
    with timer.stage("translation_averaging"):
        pos = position_cameras(component, R_abs, graph_edges, attach, ev.pairs, ev.matches, ev.normalised, ev.cameras, ev.features,
                               cfg.two_view, cfg.view_graph.attach_min_inliers, cfg.translation, cfg.positioning, cfg.seed,
                               progress=timer.counts("translation_averaging"))
    cam_from_world = {g: Rigid3(R_abs[k], -R_abs[k] @ pos.centres[k]) for k, g in enumerate(component)}
    weak = weakly_constrained(len(component), pos.edges)
    in_graph = set(graph_edges)
    tier = np.array([2 if e in attach else (1 if e in in_graph else 0) for e in ra_edges], dtype=np.int64)
    support = np.array([[g.num_inliers, g.num_matches, len(g.box_matches), g.median_tri_angle_deg, float(g.affine)] for g in (ev.pairs[e] for e in ra_edges)],
                       dtype=np.float64).reshape(-1, SUPPORT_COLUMNS)
    local = {g: k for k, g in enumerate(component)}
    outside = np.zeros(len(component), dtype=bool)
    for part in parts[1:]:
        outside[[local[g] for g in part]] = True
    weak_mask = np.zeros(len(component), dtype=bool)
    weak_mask[list(weak)] = True
    raw = {"n": len(component), "edge_index": np.asarray(idx, dtype=np.int64).reshape(-1, 2), "R_rel": np.array(R_rel, dtype=np.float64).reshape(-1, 3, 3),
           "support": support, "tier": tier, "R_abs": np.array(R_abs, dtype=np.float64), "centres": None if pos.centres is None else np.array(pos.centres, dtype=np.float64),
           "direction_edges": np.asarray(pos.edges, dtype=np.int64).reshape(-1, 2), "directions": np.array(pos.directions, dtype=np.float64).reshape(-1, 3),
           "outside_main_part": outside, "weakly_constrained": weak_mask}
    return ComponentPoses(cam_from_world, pos, list(ra_edges), parts, list(weak), decision, raw)


def reconstruct_component(
    component: list[int],
    graph: ViewGraph,
    ev: Evidence,
    cfg: RunConfig,
    timer: _Timer,
    nets: dict | None = None,
    confidence: "ConfidenceParams | ConfidenceWeights | None" = None,
) -> ModelResult:
    """:func:`pose_component`, the confidence and triangulation of one connected component (global image indices)."""
    poses = pose_component(component, graph, ev, cfg, timer, nets)
    cam_from_world, pos = poses.cam_from_world, poses.positions
    comp = set(component)
    graph_edges = [e for e in graph.edges if e[0] in comp and e[1] in comp]
    conf: dict[int, float] = {}
    if confidence is not None:
        with timer.stage("confidence"):  # the first component's also reads the weights
            params = confidence.get() if isinstance(confidence, ConfidenceWeights) else confidence
            if params is not None:
                conf = {g: float(p) for g, p in zip(component, predict(params, poses.confidence_inputs))}
    with timer.stage("triangulation"):
        seeds = {e: ev.pairs[e].inlier_matches for e in graph_edges}
        seeds.update({e: m for e, m in pos.inliers.items() if e not in seeds})
        xyz, kept, errors, ambiguous, num_tracks = triangulate_model(component, cam_from_world, seeds, ev.matches, ev.cameras, ev.features, ev.normalised, cfg)
    stats = {
        "num_images": len(component), "num_edges": int(len(poses.edges)), "num_translation_edges": int(len(pos.edges)),
        "weakly_constrained_images": [component[k] for k in poses.weakly_constrained],
        "positioned_with_points": pos.positioned_with_points,
        "roughly_registered_images": sorted(k for part in poses.parts[1:] for k in part),  # outside the largest part
        "num_tracks": num_tracks, "num_ambiguous_tracks": int(ambiguous), "num_points3D": int(len(xyz)),
        "mean_track_length": float(np.mean([len(t) for t in kept])) if kept else 0.0,
        "mean_reprojection_error_px": float(np.mean(errors)) if len(errors) else 0.0,
    }
    if poses.rotation_decision is not None:
        stats["rotation_network"] = poses.rotation_decision
    return ModelResult(image_ids=sorted(component), cam_from_world=cam_from_world, points_xyz=xyz, points_rgb=_track_colours(kept, ev.features),
                       points_error=errors, tracks=kept, edges=list(poses.edges), stats=stats, confidence=conf)


def _track_colours(tracks: list[np.ndarray], features: list[ImageFeatures]) -> np.ndarray:
    """(P, 3) uint8: each point's colour is its first observation's."""
    return np.array([features[int(t[0, 0])].colors[int(t[0, 1])] for t in tracks], dtype=np.uint8).reshape(-1, 3)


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
    loader = _NetworksLoader(cfg, preload)
    try:
        return _run(images_dir, boxes_path, cfg, progress, loader, t_start)
    finally:
        loader.close()


class _NetworksLoader:
    """The run's handle on the networks' loading (:func:`prago_cli.networks.worker.start_loading`): the caller's, one
    started at once when the networks load early (:func:`~prago_cli.networks.worker.loads_early`: importing torch
    and loading the scripted modules take longer than the networks run, so they load behind feature extraction and
    matching), or one started when the view graph turns out to need them."""

    def __init__(self, cfg: RunConfig, given=None):
        from prago_cli.networks.worker import loads_early

        self.handle = given
        if given is None and loads_early(cfg):
            self.start(cfg)
        elif given is None:
            self._verify(cfg)

    @staticmethod
    def _verify(cfg: RunConfig) -> None:
        """Weights the run may load later are checked now (present, checksums), so that bad ones fail before any work."""
        from prago_cli.networks.weights import verify_weights
        from prago_cli.networks.worker import wants_networks, weights_folder

        if wants_networks(cfg.networks.refine, cfg.rotation.method):
            folder = weights_folder(cfg.networks.weights_dir)
            if folder is not None:
                verify_weights(folder)

    def start(self, cfg: RunConfig):
        if self.handle is None:
            from prago_cli.networks.worker import start_loading

            self.handle = start_loading(cfg.networks.refine, cfg.rotation.method, cfg.networks.weights_dir)
        return self.handle

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()


def _run(images_dir: Path, boxes_path: Path, cfg: RunConfig, progress: Progress | None, loader: _NetworksLoader, t_start: float) -> RunResult:
    """The stages in order (see the module docstring); :func:`run` owns the networks' loader."""
    timer = _Timer(progress)
    confidence = ConfidenceWeights(cfg)
    edge_weights = EdgeWeights(cfg)
    with timer.stage("inputs"):
        images, boxes_by_index, cameras, warnings = _read_inputs(images_dir, boxes_path, cfg)
    boxes, active, left_out = _images_with_boxes(images, boxes_by_index, boxes_path)
    ev, affine_pass, pairs_report, planar_report = _two_view_evidence(images, cameras, boxes, active, cfg, timer, progress)
    edge_report = None
    if edge_weights.get() is not None:
        with timer.stage("edge_reliability"):
            ev.pairs, edge_report = judge_edges(len(images), ev, edge_weights.params, cfg)
        edge_report["dropped"] = [{"image1": images[i].name, "image2": images[j].name, "probability": p} for i, j, p in edge_report["dropped"]]
        if "alternatives" in edge_report:
            for c in edge_report["alternatives"]["changed"]:
                i, j = c.pop("pair")
                c.update(image1=images[i].name, image2=images[j].name)
    warnings += edge_weights.notes
    with timer.stage("view_graph"):
        graph = build_view_graph(len(images), ev.pairs, cfg.view_graph, active=active)
        left_out.update({images[k].name: reason for k, reason in graph.left_out.items()})
    counts = _counts(images, active, ev.features, ev.matches, ev.pairs, graph)
    counts["pair_selection"] = pairs_report
    counts["planar"] = {"planar_pairs": planar_report["planar_pairs"],
                        "changed": [{"image1": images[c["pair"][0]].name, "image2": images[c["pair"][1]].name,
                                     **{k: v for k, v in c.items() if k != "pair"}} for c in planar_report["changed"]]}
    counts["edge_reliability"] = edge_report  # None: the network did not run (off, or no weights)
    if affine_pass is not None:
        counts["affine_pass"] = affine_pass
    decision = consult_decision(graph, ev.pairs, cfg)
    if decision["consult"]:
        preload = loader.start(cfg)
    else:  # nothing for the networks to do: the classical path, and no torch
        cfg, preload = skip_networks(cfg), None
    nets, cfg, net_notes = resolve_networks(cfg, len(active), preload)
    warnings += net_notes
    counts["networks"] = {"refine": cfg.networks.refine == "on", "rotation_averaging": cfg.rotation.method,
                          "consulted": decision["consult"], "reason": decision["reason"],
                          "weakly_held": [images[k].name for k in decision["weakly_held"]]}
    if cfg.networks.refine == "on" and nets is not None:
        with timer.stage("refinement"):
            counts["refinement"] = _refine_pairs(ev, graph, nets, cfg)
    if not graph.components:
        raise _no_edge_error(cfg, counts, images_dir)
    models = [reconstruct_component(comp, graph, ev, cfg, timer, nets, confidence) for comp in graph.components]
    warnings += confidence.notes
    counts["networks"]["confidence"] = confidence.params is not None
    cameras = ev.cameras
    if cfg.bundle_adjust.enabled:
        with timer.stage("bundle_adjustment"):
            models, cameras = _bundle_adjust(models, images, ev, cfg)
    elif cfg.bundle_adjust.clean_tracks:
        with timer.stage("clean_tracks"):
            models = _clean_tracks(models, images, ev, cfg)
    models.sort(key=lambda m: (-len(m.image_ids), m.image_ids[0]))
    warnings += _rough_warnings(models, images, cfg) + _confidence_warnings(models, images)
    _final_counts(counts, models, timer, loader.handle, t_start)
    if loader.handle is not None:
        warnings += loader.handle.notes  # e.g. the worker process failed and the networks ran here instead
    return RunResult(images=images, cameras=cameras, features=ev.features, pairs=ev.pairs, models=models, left_out=left_out,
                     stats=counts, timings=timer.timings, config=cfg.to_dict(), warnings=warnings)


def judge_edges(n: int, ev: Evidence, params, cfg: RunConfig) -> tuple[dict, dict]:
    """The edge stage with the run's ``networks.edge_*`` settings (``prago run`` and ``prago graphs``' runs both call
    it): under ``edge_alternatives``, the verified pairs under ``edge_threshold`` first get candidate poses and the
    network's choice among them (:func:`~prago_cli.stages.edge_reliability.choose_alternatives`); then every pair is
    judged (:func:`~prago_cli.stages.edge_reliability.judge_pairs`). Returns the pairs and the report (with
    ``alternatives``: pairs given candidates, and per changed pair its candidate kind and probabilities)."""
    net = cfg.networks
    pairs = ev.pairs
    alt_report = None
    if net.edge_alternatives:
        keys, x = pair_features(n, pairs)
        prob = edge_probabilities(params, x) if keys else np.zeros(0)
        weak = [p for p, v in zip(keys, prob.tolist()) if v < net.edge_threshold and pairs[p].status == "ok"]

        def candidates(p):
            i, j = p
            return alternative_poses(pairs[p], ev.cameras[i], ev.cameras[j], ev.features[i], ev.features[j], ev.matches[p],
                                     ev.boxes[i], ev.boxes[j], cfg.two_view, cfg.seed, tuple(net.edge_alternative_kinds))

        with ThreadPoolExecutor(max_workers=max(1, cfg.num_threads)) as pool:  # USAC releases the GIL; per-pair seeds
            alts = {p: a for p, a in zip(weak, pool.map(candidates, weak)) if a}
        pairs, rep = choose_alternatives(n, pairs, params, alts, net.edge_alternatives_margin)
        alt_report = {"num_pairs": len(weak), **rep}
    pairs, report = judge_pairs(n, pairs, params, net.edge_threshold, net.edge_bridge_threshold, net.edge_weight_floor)
    if alt_report is not None:
        report["alternatives"] = alt_report
    return pairs, report


class _NumpyWeights:
    """A numpy network's weights: found when the run starts (``on`` without them is an error, exit code 6, before
    any work), read when first needed. Under ``auto`` a run without weights, or with an unreadable file (a note in
    ``notes``), goes without the network; ``off`` never looks. Subclasses name the network, its file and loader."""

    what = ""  # the network's name in messages
    without = ""  # what a run without it lacks
    file_name = ""

    def __init__(self, mode: str, weights_dir: str | None):
        from prago_cli.errors import WeightsError
        from prago_cli.networks.weights import find_numpy_weights

        self.params = None
        self.notes: list[str] = []
        self.strict = mode == "on"
        self.path = None if mode == "off" else find_numpy_weights(self.file_name, weights_dir)
        if self.path is None and self.strict:
            raise WeightsError(f"no {self.what} weights ({self.file_name}) in the weights folders; prago info lists them")

    def _load(self, path: Path):
        raise NotImplementedError

    def get(self):
        if self.params is None and self.path is not None:
            try:
                self.params = self._load(self.path)
            except Exception as err:  # noqa: BLE001 - a damaged file: the run goes on without the network
                from prago_cli.errors import WeightsError

                if self.strict:
                    raise WeightsError(f"cannot read the {self.what} weights: {err}", path=self.path) from err
                self.notes.append(f"{self.what} weights unreadable ({self.path}: {type(err).__name__}); {self.without}")
                self.path = None
        return self.params


class ConfidenceWeights(_NumpyWeights):
    """The per-camera confidence's weights (``networks.confidence``)."""

    what, without, file_name = "confidence", "no per-camera confidence", CONFIDENCE_FILE

    def __init__(self, cfg: RunConfig):
        super().__init__(cfg.networks.confidence, cfg.networks.weights_dir)

    def _load(self, path: Path) -> ConfidenceParams:
        return load_params(path)


class EdgeWeights(_NumpyWeights):
    """The edge-reliability network's weights (``networks.edges``)."""

    what, without, file_name = "edge-reliability", "every estimated pair kept", EDGES_FILE

    def __init__(self, cfg: RunConfig):
        super().__init__(cfg.networks.edges, cfg.networks.weights_dir)

    def _load(self, path: Path):
        from prago_cli.stages.edge_reliability import load_params as load_edge_params

        return load_edge_params(path)


def _read_inputs(images_dir: Path, boxes_path: Path, cfg: RunConfig):
    """Images, the boxes file's boxes per image index, intrinsics and the readers' warnings."""
    images = list_images(Path(images_dir))
    boxes_by_index, warnings = load_boxes(Path(boxes_path), images, cfg.boxes)
    cameras, cam_warnings = resolve_cameras(images, cfg.cameras)
    if cfg.pairs.method == "file":
        from prago_cli.stages.pairs import read_pairs_file

        if not cfg.pairs.file:
            raise InputError("pairs method 'file' needs a pairs file (--pairs FILE or --set pairs.file=PATH)")
        read_pairs_file(Path(cfg.pairs.file), images)  # a bad pairs file fails now, before any features
    return images, boxes_by_index, cameras, warnings + cam_warnings


def _images_with_boxes(images: list[ImageInfo], boxes_by_index: dict[int, ImageBoxes], boxes_path: Path):
    """Per image its boxes (empty where the file has none), the images that take part (those with boxes) and
    why the others do not. Fewer than 2 taking part is an input error."""
    boxes: list[ImageBoxes] = []
    active: list[int] = []
    left_out: dict[str, str] = {}
    for k, im in enumerate(images):
        b = boxes_by_index.get(k)
        if b is None:
            left_out[im.name] = "not in the boxes file"
            boxes.append(ImageBoxes.empty())
        else:
            boxes.append(b)
            if len(b) == 0:
                left_out[im.name] = "no boxes"
            else:
                active.append(k)
    if len(active) < 2:
        raise InputError(f"only {len(active)} of {len(images)} images have boxes; prago needs at least 2", path=boxes_path)
    for k in active:  # a truncated or empty file fails the run now, not after every other image's features
        check_image_file(images[k].path)
    return boxes, active, left_out


def _two_view_evidence(images, cameras, boxes, active, cfg: RunConfig, timer: _Timer, progress) -> tuple[Evidence, dict | None, dict, dict]:
    """Features, the pairs to match (:func:`~prago_cli.stages.pairs.select_pairs`), their matches, two-view geometry,
    ``auto``'s affine pass, the normalised keypoints and the planar pairs' poses (:mod:`~prago_cli.stages.planar`); with
    the affine pass's, the pair selection's and the planar stage's reports."""
    with timer.stage("features"):
        feats_active = extract_features([images[k] for k in active], cfg.features, progress=progress)
    features = [_EMPTY_FEATURES] * len(images)
    for k, f in zip(active, feats_active):
        features[k] = f
    with timer.stage("pairs"):
        pair_list, pairs_report = select_pairs(images, active, features, cfg.pairs, cfg.seed)
    with timer.stage("matching"):
        matches = match_all_pairs(features, cfg.matching, pairs=pair_list, progress=progress)
    with timer.stage("two_view"):
        two_view_cfg = config_for_images(cfg.two_view, len(active))  # the probe from probe_min_images images
        pairs = estimate_all_pairs(cameras, features, matches, boxes, two_view_cfg, cfg.box_association, cfg.num_threads, cfg.seed, progress)
        pairs = _settle_probed_pairs(cameras, features, matches, boxes, pairs, active, cfg, progress)
    affine_pass = None
    if cfg.features.method == "auto":
        features, matches, pairs, affine_pass = _affine_pass(images, cameras, boxes, features, matches, pairs, active, cfg, timer, progress)
    on = set(active)
    normalised = [normalise_keypoints(cameras[k], features[k].keypoints) if k in on else np.zeros((0, 2)) for k in range(len(images))]
    with timer.stage("planar"):
        pairs, planar = resolve_planar_pairs(pairs, normalised, cameras, cfg.planar, cfg.two_view, cfg.seed)
    return Evidence(cameras=cameras, boxes=boxes, features=features, matches=matches, pairs=pairs, normalised=normalised), affine_pass, pairs_report, planar


_EMPTY_FEATURES = ImageFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8))


def _refine_pairs(ev: Evidence, graph: ViewGraph, nets: dict, cfg: RunConfig) -> dict:
    """The refinement network on the pairs of the components, each answer checked (:func:`check_refined`);
    updates ``ev.pairs`` and returns the network's report."""
    from prago_cli.networks.apply import refine_pairs

    selected = [p for c in graph.components for p, g in ev.pairs.items()
                if p[0] in c and p[1] in c and (g.status == "ok" or p in graph.edges)]
    refined, report = refine_pairs(nets["refine"], ev.pairs, selected, ev.cameras, ev.boxes)
    ev.pairs, report["rejected_by_matches"] = check_refined(ev.pairs, refined, ev.matches, ev.normalised, ev.cameras, cfg)
    return report


def _no_edge_error(cfg: RunConfig, counts: dict, images_dir: Path) -> NoReconstructionError:
    return NoReconstructionError(
        "the view graph has no edge: no image pair has "
        f"{cfg.box_association.min_box_matches}+ matched boxes and {cfg.two_view.min_inliers}+ 5-point inliers "
        f"({counts['num_pairs_with_box_matches']} of {counts['num_pairs']} pairs had enough matched boxes, "
        f"{counts['num_candidate_edges']} passed the 5-point check)",
        path=images_dir, stats=counts,
    )


def _rough_warnings(models: list[ModelResult], images: list[ImageInfo], cfg: RunConfig) -> list[str]:
    """A warning per model that holds images attached only through attach-tier pairs."""
    out = []
    for k, m in enumerate(models):
        rough = m.stats.get("roughly_registered_images") or []
        if rough:
            shown = ", ".join(images[g].name for g in rough[:4]) + (", ..." if len(rough) > 4 else "")
            out.append(
                f"model {k}: {len(rough)} of {len(m.image_ids)} images are held to the rest only by pairs with "
                f"{cfg.view_graph.attach_min_inliers}-{cfg.two_view.min_inliers - 1} 5-point inliers, so their poses are rough "
                f"({shown}; roughly_registered_images in prago_run.json; --attach-min-inliers 0 leaves them out)")
    return out


def _confidence_warnings(models: list[ModelResult], images: list[ImageInfo]) -> list[str]:
    """One warning naming the registered images whose confidence is under ``CONFIDENCE_WARN_BELOW``."""
    from prago_cli.report import low_confidence_warning

    confs = {images[k].name: c for m in models for k, c in m.confidence.items()}
    w = low_confidence_warning(confs, CONFIDENCE_WARN_BELOW)
    return [w] if w else []


def _final_counts(counts: dict, models: list[ModelResult], timer: _Timer, preload, t_start: float) -> None:
    counts["num_models"] = len(models)
    timer.timings.setdefault("refinement", 0.0)
    counts["num_registered_images"] = int(sum(len(m.image_ids) for m in models))
    timer.timings["total"] = time.perf_counter() - t_start
    counts["peak_rss_mb"] = {"process_after_stage": dict(timer.peak_rss_mb),
                             "networks_worker": preload.peak_rss_mb() if hasattr(preload, "peak_rss_mb") else None}


def _settle_probed_pairs(cameras, features, matches, boxes, pairs, active, cfg: RunConfig, progress) -> dict:
    """The full USAC run for the pairs whose two-view estimate is only the probe's (``PairGeometry.probe_only``,
    see ``TwoViewConfig.probe_confidence``) and that lie between the parts that the strong pairs hold together
    (:func:`~prago_cli.stages.view_graph.pairs_between_parts`, as the affine pass splits them). Those are the
    pairs that the view graph's weak and attach tiers and the affine pass can use; with their full runs these
    decide as they would without the probe. A probed pair inside a part is left as it is: no tier adds it, and
    the rotation averaging's candidate edges miss it where the full run would find ``min_inliers`` or more
    inliers after the probe found under ``probe_min_inliers`` (1 of the 1,132
    estimated pairs of three real_train windows and bench_speed's 30 images)."""
    if not any(g.probe_only for g in pairs.values()):  # the probe was off or kept nothing
        return pairs
    todo = [p for p in pairs_between_parts(len(cameras), pairs, cfg.view_graph, active=active,
                                           bridge_min_inliers=cfg.features.affine_bridge_min_inliers) if pairs[p].probe_only]
    if not todo:
        return pairs
    settled = estimate_all_pairs(cameras, features, {p: matches[p] for p in todo}, boxes, without_probe(cfg.two_view), cfg.box_association,
                                 cfg.num_threads, cfg.seed, progress)
    return {**pairs, **settled}


def _better(new: PairGeometry, old: PairGeometry, strong_min_inliers: int, min_gain: float = 0.0) -> bool:
    """A pair's re-estimate replaces the first one when it is a candidate edge that the first is not, or has
    more inliers at the same status (a ``few_inliers`` pair can still attach cameras). A first estimate
    that is a strong edge (a weak single link, see :func:`_affine_pass`) is kept: SIFT's matches are the
    more precise, and the pass's other pairs between the parts now check it through cycles (replacing
    them measured worse: TUM median 0.67 against 0.56 degrees over the 20 subsets, seed 1).

    ``min_gain`` (``features.affine_min_gain``; 0, the default: off): the re-estimate needs at least this many times
    the first's inliers, rounded up. The affine pass's richer descriptors also find more chance inliers: on
    ethiopianHead:30 all 7 of its replacements were 7-178 degrees off. At 1.3 that run went 38.5 -> 1.03 deg, but
    ethiopianHead:20 3.28 -> 30.0 deg (docs/benchmarks.md), so the rule is not on by default."""
    if old.status == "ok" and old.num_inliers >= strong_min_inliers:
        return False
    if min_gain > 0 and new.num_inliers < math.ceil(min_gain * old.num_inliers):
        return False
    rank = {"ok": 2, "few_inliers": 1}
    return (rank.get(new.status, 0), new.num_inliers) > (rank.get(old.status, 0), old.num_inliers)


def affine_pass_pairs(n: int, matches: dict, pairs: dict, active: list[int], cfg: RunConfig) -> list[tuple[int, int]]:
    """The pairs that ``--features auto``'s affine pass re-matches: those between the parts that SIFT's strong
    pairs leave apart, a single strong link of under ``affine_bridge_min_inliers`` inliers not counting
    (:func:`~prago_cli.stages.view_graph.pairs_between_parts`); at most ``affine_max_pairs``, most putative
    matches first; in pair order. ``prago graphs`` calls it on each subset's cached evidence."""
    todo = pairs_between_parts(n, pairs, cfg.view_graph, active=active, bridge_min_inliers=cfg.features.affine_bridge_min_inliers)
    ranked = sorted(todo, key=lambda p: (-len(matches[p]), p))
    cap = cfg.features.affine_max_images
    chosen: list[tuple[int, int]] = []
    held: set[int] = set()
    for p in ranked:
        if len(chosen) == cfg.features.affine_max_pairs:
            break
        if cap and len(held | set(p)) > cap:
            continue  # it would add images beyond the bound; a later pair among the images held may still come
        chosen.append(p)
        held.update(p)
    return sorted(chosen)


def keep_better_pairs(matches: dict, pairs: dict, todo: list[tuple[int, int]], new_matches: dict, new_pairs: dict,
                      cfg: RunConfig) -> tuple[dict, dict, int]:
    """The affine pass's re-estimates of ``todo`` kept where they are better supported (:func:`_better`):
    (matches, pairs, how many were replaced), new dicts."""
    matches, pairs = dict(matches), dict(pairs)
    improved = 0
    for p in todo:
        if _better(new_pairs[p], pairs[p], cfg.view_graph.strong_min_inliers, cfg.features.affine_min_gain):
            matches[p], pairs[p] = new_matches[p], dataclasses.replace(new_pairs[p], affine=True)
            improved += 1
    return matches, pairs, improved


def _affine_pass(images, cameras, boxes, features, matches, pairs, active, cfg: RunConfig, timer: _Timer, progress):
    """``--features auto``: asift for the images of the pairs :func:`affine_pass_pairs` names, those pairs
    re-matched and re-estimated, and each re-estimate kept where it is better supported
    (:func:`keep_better_pairs`). Returns (features, matches, pairs, what the pass did: for the stats)."""
    todo = affine_pass_pairs(len(images), matches, pairs, active, cfg)
    if not todo:
        return features, matches, pairs, {"pairs": 0, "images": 0, "pairs_improved": 0}
    upgraded = sorted({k for p in todo for k in p})
    with timer.stage("features"):
        ups = upgrade_features([images[k] for k in upgraded], [features[k] for k in upgraded], cfg.features, progress)
    features = list(features)
    for k, u in zip(upgraded, ups):
        features[k] = u.union  # SIFT keypoints first and unchanged: the other pairs' matches stay valid
    with timer.stage("matching"):
        new_matches = match_upgraded_pairs(dict(zip(upgraded, ups)), todo, cfg.matching, progress)
    with timer.stage("two_view"):
        # the full USAC run for every re-matched pair (no probe): these are the pairs that decide how the parts join
        new_pairs = estimate_all_pairs(cameras, features, new_matches, boxes, without_probe(cfg.two_view), cfg.box_association,
                                       cfg.num_threads, cfg.seed, progress)
    matches, pairs, improved = keep_better_pairs(matches, pairs, todo, new_matches, new_pairs, cfg)
    return features, matches, pairs, {"pairs": len(todo), "images": len(upgraded), "pairs_improved": improved}


def _bundle_adjust(models: list[ModelResult], images: list[ImageInfo], ev: Evidence, cfg: RunConfig):
    """BA, then re-triangulate all pairs with the refined poses (as a global mapper does), then BA again. Before the
    first re-triangulation, cameras the adjustment could not bring back are placed again by PnP on the adjusted points
    (``registration``). Returns (models, cameras: refined where intrinsics were refined)."""
    from prago_cli.stages.bundle_adjustment import bundle_adjust_model

    out = []
    cameras, features = ev.cameras, ev.features
    for m in models:
        for r in range(max(1, cfg.bundle_adjust.retriangulation_rounds + 1)):
            m, cameras = bundle_adjust_model(m, images, cameras, features, cfg.bundle_adjust)
            if r == cfg.bundle_adjust.retriangulation_rounds:
                break
            poses = m.cam_from_world
            if r == 0:
                poses = _reregister(m, images, cameras, ev, cfg)
            m = _retriangulate(m, poses, cameras, ev, cfg)
        out.append(m)
    return out, cameras


def _retriangulate(m: ModelResult, cam_from_world: dict, cameras: list[CameraSpec], ev: Evidence, cfg: RunConfig) -> ModelResult:
    """The model's tracks built again from its pairs with the given poses (and ``cameras``' intrinsics)."""
    features = ev.features
    seeds = {e: ev.pairs[e].inlier_matches for e in m.edges if e in ev.pairs}
    # the keypoints normalised with the adjusted intrinsics (where they were refined, ev.normalised's are stale)
    normalised = list(ev.normalised)
    for k in m.image_ids:
        normalised[k] = normalise_keypoints(cameras[k], features[k].keypoints)
    xyz, kept, errors, _, _ = triangulate_model(m.image_ids, cam_from_world, seeds, ev.matches, cameras, features, normalised, cfg)
    return ModelResult(m.image_ids, dict(cam_from_world), xyz, _track_colours(kept, features), errors, kept, m.edges, dict(m.stats),
                       dict(m.confidence))


def _reregister(m: ModelResult, images: list[ImageInfo], cameras: list[CameraSpec], ev: Evidence, cfg: RunConfig) -> dict:
    """The model's poses, with the cameras that explain few of their 2D-3D correspondences placed again by PnP on the
    model's points (:mod:`stages.registration`); what moved goes to ``m.stats["reregistered"]``."""
    from prago_cli.stages.registration import reregister_cameras

    reg = reregister_cameras(m, cameras, ev.features, ev.matches, cfg.registration, cfg.seed)
    if reg.replaced:
        # the averaging's confidence spoke of the pose it gave; a camera placed again has none
        m.confidence = {k: c for k, c in m.confidence.items() if k not in reg.replaced}
        m.stats["reregistered"] = [{"image": images[k].name, "inliers_before": reg.inliers_before[k], "inliers_after": reg.inliers_after[k],
                                    "correspondences": reg.correspondences[k]} for k in reg.replaced]
    return reg.cam_from_world


def _clean_tracks(models: list[ModelResult], images: list[ImageInfo], ev: Evidence, cfg: RunConfig) -> list[ModelResult]:
    """``--clean-tracks``: each model's own poses with the tracks that ``--bundle-adjust`` ends with (its robust
    round, filters and re-triangulation), their points triangulated again with those poses. ``colmap
    bundle_adjuster`` from this model, run twice (the second from the first's output), reaches what ``--bundle-adjust``
    reaches (docs/benchmarks.md)."""
    from prago_cli.stages.triangulation import triangulate_fixed_tracks

    adjusted, _ = _bundle_adjust(models, images, ev, cfg)
    out = []
    index = {im.name: k for k, im in enumerate(images)}
    for m, a in zip(models, adjusted):
        poses = {k: m.cam_from_world[k] for k in m.image_ids}
        moved = [index[r["image"]] for r in a.stats.get("reregistered", [])]
        placed = _into_frame(a.cam_from_world, poses, moved) if moved else {}  # a camera placed again by PnP: its adjusted
        poses.update(placed)  # pose, brought into this model's frame
        xyz, kept, errors = triangulate_fixed_tracks(a.tracks, ev.cameras, [f.keypoints for f in ev.features], ev.normalised, poses)
        stats = dict(m.stats)
        if placed:
            stats["reregistered"] = [r for r in a.stats["reregistered"] if index[r["image"]] in placed]
        stats.update(num_points3D=int(len(xyz)), clean_tracks=True,
                     clean_tracks_points_behind=int(len(a.tracks) - len(kept)),
                     clean_tracks_adjusted_reprojection_error_px=a.stats.get("ba_mean_reprojection_error_after_px"))  # what BA reaches
        out.append(ModelResult(m.image_ids, poses, xyz, _track_colours(kept, ev.features), errors, kept, m.edges, stats,
                               {k: c for k, c in m.confidence.items() if k not in placed}))
    return out


def _into_frame(adjusted: dict[int, Rigid3], initial: dict[int, Rigid3], moved: list[int]) -> dict[int, Rigid3]:
    """The poses of ``moved`` from ``adjusted``'s world into ``initial``'s, by the similarity that maps the adjusted
    centres of the other cameras onto their initial ones (``X_initial = s R X_adjusted + t``)."""
    from prago_cli.evaluation import umeyama_sim3

    rest = [k for k in initial if k not in moved]
    if len(rest) < 3:  # no frame to map through: the initial poses stay
        return {}
    s, R, t = umeyama_sim3(np.array([adjusted[k].centre() for k in rest]), np.array([initial[k].centre() for k in rest]))
    # x_cam = Rc X_adj + tc = Rc R^T (X_init - t) / s + tc; scaled by s (the same image): Rc R^T X_init + (s tc - Rc R^T t)
    return {k: Rigid3(adjusted[k].R @ R.T, s * adjusted[k].t - adjusted[k].R @ R.T @ t) for k in moved}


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
        "num_pairs_probe_only": int(sum(1 for g in pairs.values() if g.probe_only)),  # two-view answer: the probe's
    }
