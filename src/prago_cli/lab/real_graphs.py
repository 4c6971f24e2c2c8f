"""``prago graphs``: PoserNet-format view graphs from real images with a COLMAP ground truth.

A *scene* is a folder with ``images/``, ``gt/`` (a COLMAP model: intrinsics and ``cam_from_world`` of every
image) and a boxes file (``boxes.json`` in the folder, or one given per scene, e.g. from ``prago detect``).
For each scene:

1. **Subsets.** ``num_graphs`` sets of ``size`` images (5-30; for each of several sizes), drawn under ``seed``: a first image uniformly,
   then, one at a time, an image *covisible* with one already drawn (the ground-truth viewing directions
   within ``max_view_angle_deg``: the rule for object-centric captures, where every camera looks at the
   object); a set seen before is drawn again. Or the named subsets of a ``subsets.json``.
2. **Evidence, cached.** The runtime's own stages, on the scene's images with the ground-truth intrinsics:
   SIFT features (:func:`~prago_cli.stages.features.extract_features`), matching and two-view geometry
   (box association + 5-point) of every pair that some subset holds, computed once per image and per pair
   and kept under ``cache_dir`` (keyed by the configuration), so that a second call, more graphs or a
   larger size redo no extraction. A pair's RANSAC seed is :func:`~prago_cli.stages.two_view.pair_seed` of
   its indices in the *scene* (``prago run`` on a folder holding just the subset seeds it by the indices in
   that folder: the same estimator, another random draw).
   Then ``--features auto``'s affine pass, as ``prago run`` runs it on each subset: the pairs it would re-match
   there (:func:`~prago_cli.pipeline.affine_pass_pairs` on the subset's SIFT evidence), each image's asift
   upgrade and each such pair's re-match and full two-view run computed once per scene and cached too; per
   subset the re-estimates replace the SIFT ones where ``prago run`` keeps them
   (:func:`~prago_cli.pipeline.keep_better_pairs`).
3. **The run's own poses.** Per subset, ``prago run``'s view graph, rotation averaging and translation
   averaging (:func:`~prago_cli.pipeline.pose_component`) on the cached evidence; each camera's rotation
   error after the model's best global rotation (as ``prago eval`` measures it), and the per-camera
   confidence inputs (:func:`~prago_cli.stages.confidence.confidence_inputs`) that ``prago run`` computes.

Left out on purpose: the networks that refine poses and average rotations (the classical path: on real graphs
the guard rejected every network answer); the edge and confidence stages run as ``prago run``'s configuration says.

The graphs (one per subset) hold, per pair with matched boxes: the 5-point pose (``feature_5pt``), its
support (``prago_support``: inliers, putative matches, solver matches, matched boxes, median triangulation
angle, status), the matched boxes and the ground truth; ``prago_meta.run`` holds the run's per-camera
results. ``prago bench`` and ``prago train`` read them as they read the synthetic ones.

Entry point: :func:`build_graphs`; nothing here prints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from prago_cli.config import RunConfig, apply_overrides
from prago_cli.errors import InputError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.stages.confidence import SUPPORT_COLUMNS
from prago_cli.types import CameraSpec, Evidence, ImageBoxes, ImageFeatures, ImageInfo, PairGeometry

Progress = Callable[[str, int, int], None]

# the runtime configuration the graphs are built with: prago run's defaults (the affine pass included), less the
# pose-refining and rotation-averaging networks
GRAPH_OVERRIDES = ("networks.refine=off", "rotation.method=irls")
CACHE_FORMAT = "prago-graph-cache/1"
ROT_OK_DEG = 5.0  # the confidence's event: rotation error under this


@dataclass(frozen=True)
class GraphsConfig:
    sizes: tuple[int, ...] = (8,)  # images per graph (each 5-30); several: num_graphs graphs of each size
    num_graphs: int = 400  # per scene and size (sampled scenes; subsets files give their own)
    max_view_angle_deg: float = 60.0  # covisible: ground-truth viewing directions within this angle
    seed: int = 0
    overrides: tuple[str, ...] = GRAPH_OVERRIDES  # RunConfig --set items
    run: bool = True  # the run's poses, errors and confidence inputs per graph (prago_meta.run; about 1-2 s of CPU per graph)

    def __post_init__(self) -> None:
        if not self.sizes or any(not 5 <= k <= 30 for k in self.sizes) or len(set(self.sizes)) != len(self.sizes):
            raise ValueError("graph sizes must be distinct, each 5-30 images")
        if self.num_graphs < 1 or not 0.0 < self.max_view_angle_deg <= 180.0 or self.seed < 0:
            raise ValueError("need num_graphs >= 1, 0 < max_view_angle_deg <= 180, seed >= 0")

    def run_config(self) -> RunConfig:
        """The run's configuration, with every pair given the full two-view run (the probe off). ``prago run``
        probes only from ``two_view.probe_min_images`` (16) images, and then gives the full run to every probed pair
        its view graph can use (``pipeline._settle_probed_pairs``); the cache here is shared by all of a scene's
        subsets, so it holds the full-run answer, which is exactly ``prago run``'s below 16 images."""
        from prago_cli.stages.two_view import without_probe

        cfg = apply_overrides(RunConfig(seed=self.seed), list(self.overrides))
        return dataclasses.replace(cfg, two_view=without_probe(cfg.two_view))


@dataclass
class Scene:
    name: str
    root: Path
    images: list[ImageInfo]
    cameras: list[CameraSpec]
    cam_from_world: list[Rigid3]
    boxes: list[ImageBoxes]


def load_scene(root: Path, boxes_path: Path | None = None, name: str | None = None) -> Scene:
    """A scene folder: ``images/``, ``gt/`` (every image posed, PINHOLE-like intrinsics) and its boxes."""
    import pycolmap

    from prago_cli.io.boxes import load_boxes
    from prago_cli.io.conventions import rigid_from_pycolmap
    from prago_cli.io.images import list_images

    root = Path(root)
    images = list_images(root / "images")
    boxes_path = Path(boxes_path) if boxes_path is not None else root / "boxes.json"
    if not boxes_path.is_file():
        raise InputError("boxes file not found (give one per scene, e.g. from prago detect)", path=boxes_path)
    if not (root / "gt").is_dir():
        raise InputError("no gt/ COLMAP model in the scene folder", path=root)
    rec = pycolmap.Reconstruction(str(root / "gt"))
    by_name = {im.name: im for im in rec.images.values()}
    cams, poses = [], []
    for im in images:
        g = by_name.get(im.name)
        if g is None or not g.has_pose:
            raise InputError(f"image {im.name} has no ground-truth pose in gt/", path=root / "gt")
        c = rec.cameras[g.camera_id]
        cams.append(CameraSpec(c.model.name, int(c.width), int(c.height), tuple(float(v) for v in c.params), "file"))
        poses.append(rigid_from_pycolmap(g.cam_from_world()))
    by_index, _ = load_boxes(boxes_path, images)
    boxes = [by_index.get(k, ImageBoxes.empty()) for k in range(len(images))]
    return Scene(name or root.name, root, images, cams, poses, boxes)


# --------------------------------------------------------------------------------------------- subsets


def covisibility(cam_from_world: list[Rigid3], max_view_angle_deg: float) -> np.ndarray:
    """(n, n) bool: viewing directions (optical axes in the world) within the angle; False on the diagonal."""
    z = np.array([p.R[2] for p in cam_from_world])  # row 3 of R = the optical axis in world coordinates
    cos = np.clip(z @ z.T, -1.0, 1.0)
    cov = cos >= np.cos(np.radians(max_view_angle_deg))
    np.fill_diagonal(cov, False)
    return cov


def sample_subsets(cov: np.ndarray, size: int, count: int, seed: int) -> list[tuple[int, ...]]:
    """``count`` distinct sorted subsets of ``size`` images, each grown through covisible images (see the
    module docstring). Fewer when the scene does not hold that many (after 50 tries per subset)."""
    n = len(cov)
    if n < size:
        return []
    rng = np.random.default_rng(seed)
    seen: set[tuple[int, ...]] = set()
    out: list[tuple[int, ...]] = []
    misses = 0
    while len(out) < count and misses < 50 * count:
        chosen = [int(rng.integers(n))]
        reach = cov[chosen[0]].copy()
        while len(chosen) < size:
            cand = np.flatnonzero(reach)
            cand = cand[~np.isin(cand, chosen)]
            if not len(cand):
                break
            k = int(cand[rng.integers(len(cand))])
            chosen.append(k)
            reach |= cov[k]
        key = tuple(sorted(chosen))
        if len(key) < size or key in seen:
            misses += 1
            continue
        seen.add(key)
        out.append(key)
    return out


def subsets_from_file(path: Path, scene: Scene) -> list[tuple[str, tuple[int, ...]]]:
    """The named subsets of a ``subsets.json`` (``{"subsets": {"g000": [names], ...}}``)."""
    from prago_cli.io.untrusted import parse_json

    doc = parse_json(Path(path).read_bytes(), path)
    index = {im.name: k for k, im in enumerate(scene.images)}
    out = []
    for key, names in (doc.get("subsets") or {}).items():
        missing = [nm for nm in names if nm not in index]
        if missing:
            raise InputError(f"subset {key}: image {missing[0]} is not in the scene", path=path)
        out.append((str(key), tuple(sorted(index[nm] for nm in names))))
    return out


# ----------------------------------------------------------------------------------------------- cache


# options added after caches existed, whose off value computes what a configuration without them computed: left out
# of the key at that value, so that those caches stay valid
KEY_NEUTRAL = {("features", "affine_max_images"): 0, ("features", "affine_min_gain"): 0.0}


def _config_key(cfg: RunConfig) -> str:
    d = cfg.to_dict()
    used = {"seed": d["seed"]} | {k: dict(d[k]) for k in ("features", "matching", "box_association", "two_view")}
    for (section, name), off in KEY_NEUTRAL.items():
        if used[section].get(name, off) == off:
            used[section].pop(name, None)
    # auto's first pass is SIFT: the SIFT pass's evidence is one cache for both (its affine pass is kept beside it)
    used["features"] = {**used["features"], "method": "sift" if used["features"]["method"] == "auto" else used["features"]["method"]}
    return hashlib.sha256(json.dumps(used, sort_keys=True, default=str).encode()).hexdigest()[:12]


class EvidenceCache:
    """Features per image and matches + two-view geometry per pair of one scene, in scene indices, and under
    ``--features auto`` the affine pass's upgraded features per image and re-matched pairs; kept in
    ``<cache_dir>/<scene>-<config key>.pkl`` (a private cache: written by this module only)."""

    def __init__(self, scene: Scene, cfg: RunConfig, cache_dir: Path | None):
        self.scene, self.cfg = scene, cfg
        self.path = None if cache_dir is None else Path(cache_dir) / f"{scene.name}-{_config_key(cfg)}.pkl"
        self.features: dict[int, ImageFeatures] = {}
        self.matches: dict[tuple[int, int], np.ndarray] = {}
        self.pairs: dict[tuple[int, int], PairGeometry] = {}
        self.affine = _empty_affine()
        if self.path is not None and self.path.is_file():
            with open(self.path, "rb") as f:
                data = pickle.load(f)
            if data.get("format") == CACHE_FORMAT and data.get("names") == [im.name for im in scene.images]:
                self.features, self.matches, self.pairs = data["features"], data["matches"], data["pairs"]
                self.affine = data.get("affine") or _empty_affine()

    def ensure(self, pairs: list[tuple[int, int]], progress: Progress | None = None,
               subsets: list[tuple[int, ...]] | None = None) -> None:
        """Compute what ``pairs`` need and is not cached yet, then (under ``--features auto``) what the affine
        pass of each of ``subsets`` needs; save the cache."""
        changed = self._ensure_sift(pairs, progress)
        if subsets and self.cfg.features.method == "auto":
            changed = self._ensure_affine(subsets, progress) or changed
        if changed:
            self._save()

    def _ensure_sift(self, pairs: list[tuple[int, int]], progress: Progress | None) -> bool:
        from prago_cli.pipeline import _EMPTY_FEATURES
        from prago_cli.stages.features import extract_features, match_all_pairs
        from prago_cli.stages.two_view import estimate_all_pairs

        todo = sorted({p for p in pairs if p not in self.pairs})
        if not todo:
            return False
        s, cfg = self.scene, self.cfg
        need = sorted({k for p in todo for k in p} - set(self.features))
        for start in range(0, len(need), 64):
            chunk = need[start : start + 64]
            for k, f in zip(chunk, extract_features([s.images[k] for k in chunk], cfg.features)):
                self.features[k] = f
            if progress:
                progress(f"features {s.name}", min(start + 64, len(need)), len(need))
        feats = [self.features.get(k, _EMPTY_FEATURES) for k in range(len(s.images))]
        for start in range(0, len(todo), 500):
            chunk = todo[start : start + 500]
            m = match_all_pairs(feats, cfg.matching, pairs=chunk)
            geo = estimate_all_pairs(s.cameras, feats, m, s.boxes, cfg.two_view, cfg.box_association, cfg.num_threads, cfg.seed)
            for p in chunk:
                self.matches[p] = m[p].astype(np.int32)
                self.pairs[p] = geo[p]
            if progress:
                progress(f"pairs {s.name}", min(start + 500, len(todo)), len(todo))
        return True

    def _ensure_affine(self, subsets: list[tuple[int, ...]], progress: Progress | None) -> bool:
        """The affine pass's work for ``subsets``: which pairs ``prago run`` would re-match in each (on its SIFT
        evidence), then for those not cached yet the asift upgrade of their images, their re-matches and their full
        two-view runs (the same functions and seeds as ``prago run``'s pass, in scene indices)."""
        from prago_cli.pipeline import affine_pass_pairs
        from prago_cli.stages.features import match_upgraded_pairs, upgrade_features
        from prago_cli.stages.two_view import estimate_all_pairs, without_probe

        s, cfg = self.scene, self.cfg
        need: set[tuple[int, int]] = set()
        for subset in subsets:
            ev = self.evidence(subset, affine=False)
            need.update((subset[i], subset[j]) for i, j in affine_pass_pairs(len(subset), ev.matches, ev.pairs, list(range(len(subset))), cfg))
        todo = sorted(need - set(self.affine["pairs"]))
        if not todo:
            return False
        images = sorted({k for p in todo for k in p})
        ups = {}
        for start in range(0, len(images), 64):
            chunk = images[start : start + 64]
            for k, u in zip(chunk, upgrade_features([s.images[k] for k in chunk], [self.features[k] for k in chunk], cfg.features)):
                ups[k] = dataclasses.replace(u, union=_light(u.union))  # the union's descriptors are never matched
                self.affine["union"][k] = ups[k].union
            if progress:
                progress(f"affine features {s.name}", min(start + 64, len(images)), len(images))
        feats = {k: self.affine["union"][k] for k in images}
        for start in range(0, len(todo), 500):
            chunk = todo[start : start + 500]
            m = match_upgraded_pairs(ups, chunk, cfg.matching)
            flist = [feats.get(k) for k in range(len(s.images))]
            geo = estimate_all_pairs(s.cameras, flist, m, s.boxes, without_probe(cfg.two_view), cfg.box_association, cfg.num_threads, cfg.seed)
            for p in chunk:
                self.affine["matches"][p] = m[p].astype(np.int32)
                self.affine["pairs"][p] = geo[p]
            if progress:
                progress(f"affine pairs {s.name}", min(start + 500, len(todo)), len(todo))
        return True

    def _save(self) -> None:
        if self.path is None:
            return
        light = {k: _light(f) for k, f in self.features.items()}
        names = [im.name for im in self.scene.images]
        _dump(self.path, {"format": CACHE_FORMAT, "names": names, "features": self.features, "matches": self.matches, "pairs": self.pairs,
                          "affine": self.affine})
        # what the poses need (no descriptors): the workers of scene_graphs read this one
        _dump(self.light_path, {"format": CACHE_FORMAT, "names": names, "features": light, "matches": self.matches, "pairs": self.pairs,
                                "affine": self.affine})

    @property
    def light_path(self) -> Path:
        return self.path.with_suffix(".light.pkl")

    @classmethod
    def load_light(cls, scene: Scene, cfg: RunConfig, cache_dir: Path) -> "EvidenceCache":
        """The cache without descriptors (enough for :meth:`evidence` of cached pairs)."""
        c = cls(scene, cfg, None)
        c.path = Path(cache_dir) / f"{scene.name}-{_config_key(cfg)}.pkl"
        with open(c.light_path, "rb") as f:
            data = pickle.load(f)
        c.features, c.matches, c.pairs = data["features"], data["matches"], data["pairs"]
        c.affine = data.get("affine") or _empty_affine()
        return c

    def evidence(self, subset: tuple[int, ...], affine: bool = True) -> Evidence:
        """The subset's evidence in local indices (0..len(subset)-1), as ``prago run`` holds it: after the affine
        pass under ``--features auto`` (``affine=False``: the SIFT pass's)."""
        return self.evidence_and_affine(subset, affine)[0]

    def evidence_and_affine(self, subset: tuple[int, ...], affine: bool = True) -> tuple[Evidence, dict | None]:
        """:meth:`evidence` and what the affine pass did there (``prago_run.json``'s ``stats.affine_pass``; None
        when it does not run). With ``affine`` (the evidence ``prago run`` poses from), the planar pairs then take
        the pose their third images vouch for (:func:`~prago_cli.stages.planar.resolve_planar_pairs`, seeded by the
        subset's local indices, as ``prago run`` on the subset's folder seeds it)."""
        from prago_cli.stages.planar import resolve_planar_pairs

        ev, report = self._after_affine_pass(subset, affine)
        if affine:
            pairs, _ = resolve_planar_pairs(ev.pairs, ev.normalised, ev.cameras, self.cfg.planar, self.cfg.two_view, self.cfg.seed)
            ev = dataclasses.replace(ev, pairs=pairs)
        return ev, report

    def _after_affine_pass(self, subset: tuple[int, ...], affine: bool) -> tuple[Evidence, dict | None]:
        from prago_cli.pipeline import affine_pass_pairs, keep_better_pairs
        from prago_cli.stages.two_view import normalise_keypoints

        ev = self._sift_evidence(subset)
        if not affine or self.cfg.features.method != "auto":
            return ev, None
        n = len(subset)
        todo = affine_pass_pairs(n, ev.matches, ev.pairs, list(range(n)), self.cfg)
        if not todo:
            return ev, {"pairs": 0, "images": 0, "pairs_improved": 0}
        missing = [p for p in todo if (subset[p[0]], subset[p[1]]) not in self.affine["pairs"]]
        if missing:
            raise KeyError(f"the cache lacks the affine pass of pair {missing[0]} of subset {subset} (call ensure with the subset)")
        upgraded = sorted({k for p in todo for k in p})
        features = list(ev.features)
        normalised = list(ev.normalised)
        for k in upgraded:
            features[k] = self.affine["union"][subset[k]]
            normalised[k] = normalise_keypoints(ev.cameras[k], features[k].keypoints)
        new_matches = {(i, j): self.affine["matches"][(subset[i], subset[j])].astype(np.int64) for i, j in todo}
        new_pairs = {(i, j): dataclasses.replace(self.affine["pairs"][(subset[i], subset[j])], i=i, j=j) for i, j in todo}
        matches, pairs, improved = keep_better_pairs(ev.matches, ev.pairs, todo, new_matches, new_pairs, self.cfg)
        ev = dataclasses.replace(ev, features=features, matches=matches, pairs=pairs, normalised=normalised)
        return ev, {"pairs": len(todo), "images": len(upgraded), "pairs_improved": improved}

    def _sift_evidence(self, subset: tuple[int, ...]) -> Evidence:
        from prago_cli.stages.two_view import normalise_keypoints

        s = self.scene
        local = {g: k for k, g in enumerate(subset)}
        matches, pairs = {}, {}
        for a in subset:
            for b in subset:
                if a < b:
                    matches[(local[a], local[b])] = self.matches[(a, b)].astype(np.int64)
                    pairs[(local[a], local[b])] = dataclasses.replace(self.pairs[(a, b)], i=local[a], j=local[b])
        cams = [s.cameras[g] for g in subset]
        feats = [self.features[g] for g in subset]
        return Evidence(cameras=cams, boxes=[s.boxes[g] for g in subset], features=feats, matches=matches, pairs=pairs,
                        normalised=[normalise_keypoints(c, f.keypoints) for c, f in zip(cams, feats)])


def _empty_affine() -> dict:
    return {"union": {}, "matches": {}, "pairs": {}}


def _light(f: ImageFeatures) -> ImageFeatures:
    """Features without descriptors (what the poses need)."""
    return dataclasses.replace(f, descriptors=np.zeros((0, 128), np.float32), extra_descriptors=np.zeros((0, 128), np.float32),
                               extra_keypoint=np.zeros(0, np.int64))


def _dump(path: Path, data: dict) -> None:
    import os
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------ one graph


def run_subset(ev: Evidence, gt: list[Rigid3], cfg: RunConfig, edge_params=None) -> dict:
    """``prago run``'s poses on one subset's evidence: per camera its model (or None), its rotation error
    (deg, after the model's best global rotation) and each model's confidence inputs. ``edge_params``
    (:class:`~prago_cli.stages.edge_reliability.ReliabilityParams`) judges the pairs first, with ``cfg``'s
    ``networks.edge_*`` settings, as ``prago run`` does (averaging weights, unreliable bridges left out); the result
    then says how many pairs were left out (``num_dropped``)."""
    from prago_cli.evaluation import _rotation_alignment
    from prago_cli.geometry.rotations import angle_between
    from prago_cli.pipeline import _Timer, judge_edges, pose_component
    from prago_cli.stages.view_graph import build_view_graph

    n = len(ev.cameras)
    dropped = None
    if edge_params is not None:
        pairs, rep = judge_edges(n, ev, edge_params, cfg)
        ev, dropped = dataclasses.replace(ev, pairs=pairs), rep["num_dropped"]
    graph = build_view_graph(n, ev.pairs, cfg.view_graph, active=list(range(n)))
    model = [None] * n
    err = [None] * n
    models = []
    for m_idx, comp in enumerate(graph.components):
        poses = pose_component(comp, graph, ev, cfg, _Timer(None))
        Rp = np.array([poses.cam_from_world[g].R for g in comp])
        Rg = np.array([gt[g].R for g in comp])
        G = _rotation_alignment(Rp, Rg)
        e = np.degrees(angle_between(Rp @ G, Rg))
        for g, v in zip(comp, e):
            model[g], err[g] = m_idx, round(float(v), 4)
        ci = poses.confidence_inputs
        models.append({"images": list(comp), "node_x": np.round(ci.node_x, 5).tolist(), "edge_index": ci.edge_index.tolist(),
                       "edge_x": np.round(ci.edge_x, 5).tolist(), "raw": raw_to_json(poses.confidence_raw)})
    out = {"model": model, "rot_err_deg": err, "models": models}
    if dropped is not None:
        out["num_dropped"] = dropped
    return out


_ROTATIONS = ("R_rel", "R_abs")


def raw_to_json(raw: dict) -> dict:
    """:func:`~prago_cli.stages.confidence.confidence_inputs`' arguments as JSON, so that ``prago train-confidence``
    recomputes the inputs with the current code (:func:`raw_from_json`). Rotations are stored as rotation vectors:
    the graphs file keeps 6 significant digits, which costs a rotation vector about 1e-6 rad but a matrix's
    near-identity residuals up to 0.05 deg (the angle of a rounded matrix goes as the square root of its error)."""
    from scipy.spatial.transform import Rotation

    out = {}
    for k, v in raw.items():
        if v is None or isinstance(v, (int, float)):
            out[k] = v
        elif k in _ROTATIONS:
            a = np.asarray(v, dtype=np.float64).reshape(-1, 3, 3)
            out[k] = Rotation.from_matrix(a).as_rotvec().tolist() if len(a) else []
        else:
            a = np.asarray(v)
            out[k] = a.astype(int if a.dtype.kind in "biu" else float).tolist()
    return out


def raw_from_json(raw: dict) -> dict:
    """The inverse of :func:`raw_to_json` (arrays of the shapes ``confidence_inputs`` takes)."""
    from scipy.spatial.transform import Rotation

    shapes = {"edge_index": (-1, 2), "support": (-1, SUPPORT_COLUMNS), "centres": (-1, 3), "direction_edges": (-1, 2)}
    out = {}
    for k, v in raw.items():
        if k == "n" or v is None:
            out[k] = v
        elif k in _ROTATIONS:
            r = np.asarray(v, dtype=np.float64).reshape(-1, 3)
            out[k] = Rotation.from_rotvec(r).as_matrix() if len(r) else np.zeros((0, 3, 3))
        elif k == "directions":
            d = np.asarray(v, dtype=np.float64).reshape(-1, 3)
            out[k] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        elif k in ("edge_index", "direction_edges", "tier"):
            out[k] = np.asarray(v, dtype=np.int64).reshape(shapes.get(k, (-1,)))
        elif k in ("outside_main_part", "weakly_constrained"):
            out[k] = np.asarray(v, dtype=bool).reshape(-1)
        else:
            out[k] = np.asarray(v, dtype=np.float64).reshape(shapes.get(k, (-1,)))
    return out


def poser_graph(scene: Scene, subset: tuple[int, ...], ev: Evidence, run: dict, meta: dict):
    """One subset as a :class:`~prago_cli.lab.posernet_json.PoserGraph` (pairs with matched boxes as edges)."""
    from prago_cli.lab.posernet_json import PoserCamera, PoserEdge, PoserGraph, relative_from_c2w

    cams = []
    for k, g in enumerate(subset):
        c = ev.cameras[k]
        K = np.asarray(c.to_pycolmap().calibration_matrix(), dtype=np.float64)
        cams.append(PoserCamera(f"{scene.name}-{g}", scene.cam_from_world[g].inverse().matrix(), K, c.width, c.height,
                                f"{scene.name}/{scene.images[g].name}"))
    n = len(subset)
    cov = np.zeros((n, n), dtype=np.int64)
    edges = []
    for (i, j), geo in sorted(ev.pairs.items()):
        if len(geo.box_matches) == 0:
            continue
        cov[i, j] = cov[j, i] = 1
        gt = relative_from_c2w(cams[i].world_from_cam, cams[j].world_from_cam)
        est = {"feature_5pt": geo.cam2_from_cam1} if geo.cam2_from_cam1 is not None else {}
        support = {"num_inliers": int(geo.num_inliers), "num_keypoints": int(geo.num_used), "num_matches": int(geo.num_matches),
                   "num_matched_boxes": int(len(geo.box_matches)), "inlier_ratio": round(geo.num_inliers / max(geo.num_used, 1), 4),
                   "median_tri_angle_deg": round(float(geo.median_tri_angle_deg), 4)}
        edges.append(PoserEdge(i=i, j=j, pairs=np.asarray(geo.box_matches.pairs, dtype=np.int64).reshape(-1, 2), ground_truth=gt,
                               estimates=est, support=support, status={"feature_5pt": geo.status}))
    return PoserGraph(cameras=cams, detections=[b.xyxy for b in ev.boxes], covisibility=cov, edges=edges,
                      detection_seq=[scene.name] * n, origin={"file": f"real/{scene.name}", "id": meta["index"]},
                      meta={**meta, "run": run} if run is not None else meta)


# ------------------------------------------------------------------------------------------- the whole


@dataclass
class SceneSpec:
    root: Path
    boxes: Path | None = None
    subsets: Path | None = None  # a subsets.json: its subsets instead of sampled ones
    name: str | None = None
    split: str = "train"
    num_graphs: int | None = None  # this scene's count (default: GraphsConfig.num_graphs)


@dataclass
class GraphsReport:
    counts: dict[str, int] = field(default_factory=dict)  # per split
    per_scene: dict[str, dict] = field(default_factory=dict)


def scene_graphs(spec: SceneSpec, cfg: GraphsConfig, cache_dir: Path | None, progress: Progress | None = None,
                 report: GraphsReport | None = None, workers: int = 1) -> Iterator:
    """The graphs of one scene, in subset order."""
    scene = load_scene(spec.root, spec.boxes, spec.name)
    rcfg = cfg.run_config()
    if spec.subsets is not None:
        named = subsets_from_file(spec.subsets, scene)
    else:
        count = spec.num_graphs if spec.num_graphs is not None else cfg.num_graphs
        cov = covisibility(scene.cam_from_world, cfg.max_view_angle_deg)
        named = []
        for size in cfg.sizes:  # each size drawn under the same seed; one size keeps the names s00000, ...
            tag = f"n{size:02d}" if len(cfg.sizes) > 1 else ""
            named += [(f"{tag}s{k:05d}", s) for k, s in enumerate(sample_subsets(cov, size, count, cfg.seed))]
    cache = EvidenceCache(scene, rcfg, cache_dir)
    cache.ensure([(a, b) for _, s in named for ai, a in enumerate(s) for b in s[ai + 1 :]], progress, subsets=[s for _, s in named])
    stats = {"graphs": 0, "cameras": 0, "registered": 0, "under_5_deg": 0}
    tasks = [(spec, cfg, k, key, subset) for k, (key, subset) in enumerate(named)]
    if workers > 1 and cache_dir is not None and len(tasks) > 1 and cfg.run:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        import os

        del cache  # the workers read the light cache
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # one thread per worker process
            os.environ.setdefault(var, "1")
        step = max(1, min(20, -(-len(tasks) // (4 * workers))))
        chunks = [tasks[k : k + step] for k in range(0, len(tasks), step)]
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker)
        results = (g for chunk in pool.map(_graph_chunk, chunks, [cache_dir] * len(chunks)) for g in chunk)
    else:
        pool = None
        results = (_one_graph(scene, cache, rcfg, cfg, k, key, subset, spec.split) for _, _, k, key, subset in tasks)
    try:
        for k, graph in enumerate(results):
            run = graph.meta.get("run") or {"model": [], "rot_err_deg": []}
            stats["graphs"] += 1
            stats["cameras"] += graph.num_cameras
            stats["registered"] += sum(m is not None for m in run["model"])
            stats["under_5_deg"] += sum(e is not None and e < ROT_OK_DEG for e in run["rot_err_deg"])
            if progress:
                progress(f"graphs {scene.name}", k + 1, len(tasks))
            yield graph
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    if report is not None:
        report.per_scene[scene.name] = stats


def _one_graph(scene: Scene, cache: EvidenceCache, rcfg: RunConfig, cfg: GraphsConfig, k: int, key: str, subset: tuple[int, ...], split: str):
    ev, affine = cache.evidence_and_affine(subset)
    run = run_subset(ev, [scene.cam_from_world[g] for g in subset], rcfg, edge_params(rcfg)[0]) if cfg.run else None
    meta = {"generator": "prago graphs", "scene": scene.name, "subset": key, "index": k, "split": split,
            "images": [scene.images[g].name for g in subset], "seed": cfg.seed, "max_view_angle_deg": cfg.max_view_angle_deg}
    if affine is not None:
        meta["affine_pass"] = affine
    return poser_graph(scene, subset, ev, run, meta)


_WORKER_SCENES: dict = {}


def _init_worker() -> None:
    import cv2
    import pycolmap

    cv2.setNumThreads(1)
    pycolmap.logging.minloglevel = 2


def _graph_chunk(tasks: list, cache_dir: Path) -> list:
    """A worker's share: the graphs of ``tasks`` (one scene's), the scene and its light cache read once."""
    spec, cfg = tasks[0][0], tasks[0][1]
    key = (str(spec.root), spec.name, str(spec.boxes))
    if key not in _WORKER_SCENES:
        _WORKER_SCENES.clear()
        scene = load_scene(spec.root, spec.boxes, spec.name)
        rcfg = cfg.run_config()
        _WORKER_SCENES[key] = (scene, EvidenceCache.load_light(scene, rcfg, cache_dir), rcfg)
    scene, cache, rcfg = _WORKER_SCENES[key]
    return [_one_graph(scene, cache, rcfg, cfg, k, name, subset, spec.split) for _, _, k, name, subset in tasks]


_EDGE_PARAMS: dict = {}


def edge_params(cfg: RunConfig):
    """(the edge-reliability weights ``prago run`` would use under ``cfg``, their sha256), read once per process;
    (None, None) under ``networks.edges=off`` or without weights (``on`` without them: :class:`WeightsError`)."""
    key = (str(cfg.networks.edges), cfg.networks.weights_dir)
    if key not in _EDGE_PARAMS:
        from prago_cli.pipeline import EdgeWeights
        from prago_cli.networks.weights import sha256

        w = EdgeWeights(cfg)
        params = w.get()
        _EDGE_PARAMS[key] = (params, sha256(w.path) if params is not None else None)
    return _EDGE_PARAMS[key]


def build_graphs(specs: list[SceneSpec], out: Path, cfg: GraphsConfig = GraphsConfig(), cache_dir: Path | None = None,
                 overwrite: bool = False, progress: Progress | None = None, workers: int = 1) -> GraphsReport:
    """Write every scene's graphs to ``out`` (PoserNet JSON, splits as the specs say). Returns the counts.

    ``workers`` processes compute the graphs (the evidence is computed first, with ``cfg``'s threads); the file
    does not depend on it."""
    from prago_cli.lab.posernet_json import write_posernet_json

    report = GraphsReport()
    splits = sorted({s.split for s in specs}, key=lambda x: (x != "train", x))

    def gen(split):
        for spec in specs:
            if spec.split == split:
                yield from scene_graphs(spec, cfg, cache_dir, progress, report, workers)

    header = {"generator": "prago graphs", "config": dataclasses.asdict(cfg), "run_config": cfg.run_config().to_dict(),
              "edge_reliability_sha256": edge_params(cfg.run_config())[1] if cfg.run else None,
              "scenes": [{"name": s.name or Path(s.root).name, "split": s.split, "subsets": str(s.subsets) if s.subsets else None, "num_graphs": s.num_graphs} for s in specs]}
    report.counts = write_posernet_json(Path(out), {sp: gen(sp) for sp in splits}, header=header, overwrite=overwrite)
    return report
