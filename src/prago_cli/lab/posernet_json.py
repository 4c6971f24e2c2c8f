"""PoserNet's view-graph JSON (the 7-Scenes graphs of PoserNet and PRAGO): reader and writer.

File layout (``methods.md`` 1.1; the real files are ``eccv_final_objectness_set*.json``)::

    {"train": [graph, ...], "test": [graph, ...]}
    graph = {
      "cameras": {"<cam_id>": {"camera_to_world": 4x4, "K": 3x3, "K_i": 3x3, "image_path": ...,
                               "matches": {"<other_id>": [{"bb_i": [x1,y1,x2,y2], "bb_f": [...]}, ...]}}},
      "detections": {"detection_bb": [[x1,y1,x2,y2], ...], "box_matches_sparse": [[a, b], ...],
                     "detection_cam": [cam_id, ...], "detection_seq": [...], "covisibility": n x n},
      "relative_poses": {"<cam_i>": {"<cam_j>": {"ground_truth": 4x4, "feature_5pt": 4x4,
                                                "bb_centre_5pt": 4x4, ["free_keypoint": 4x4]}}},
      ["origin": {"file": ..., "id": ...}]}

Conventions (checked on every read, see :func:`read_posernet_json`):

* **Camera order is the JSON order** of ``cameras`` (node ``k`` = ``k``-th key); ``covisibility`` rows
  and columns follow it. Python's ``json`` keeps insertion order; nothing here sorts keys.
* ``camera_to_world`` is ``world_from_cam`` (7-Scenes' native pose, OpenCV camera axes).
* ``relative_poses[id_i][id_j]`` for ``i`` before ``j`` maps **camera i into camera j**:
  ``T_ij = inv(T_wc_j) @ T_wc_i`` = prago's ``cam2_from_cam1`` with 1 = i, 2 = j; 5-point entries have
  a unit translation, ``ground_truth`` a metric one.
* ``cameras[id_i].matches[id_j]`` lists matched detection pairs, ``bb_i`` in camera i and ``bb_f`` in
  camera j (README typo: it says cam_i for both). Boxes are ``[x_min, y_min, x_max, y_max]`` pixels.

Reader (``methods.md`` 1.8): for every pair ``i < j`` with ``covisibility > 0.5`` each estimate source is
taken from ``relative_poses[id_i][id_j]``, else from ``relative_poses[id_j][id_i]`` inverted (counted in
``PoserGraph.inverted_fallbacks``), else recorded as missing (counted in ``PoserGraph.missing``; the edge
stays, never silently dropped as PoserNet's loader does). The ground truth is recomputed from
``camera_to_world`` and compared with the file's ``ground_truth``: a file whose ``ground_truth`` is the
inverse (the j->i convention), or that disagrees with its cameras, raises :class:`InputError`. So does a
file whose ``feature_5pt`` rotations fit the ground truth better inverted than as stored.

Extra keys written by prago's generator (the real PoserNet loader ignores them): ``prago`` at the top
level (format, generator settings), ``prago_meta`` per graph, ``image_size`` per camera, and per
relative pose ``prago_support`` (observable support: inliers, keypoints, matched boxes, ...),
``prago_status`` (why an estimate is missing) and ``prago_truth`` (simulator-only facts such as wrong box
associations: never a network input).

Files written by :func:`write_posernet_json` hold one graph per line, so :func:`iter_posernet_json`
streams them graph by graph; any other valid file is read whole.

The reader is strict about the JSON itself: a key that appears twice in one object (``json`` would keep
the last one) is an error, and so are nesting too deep to read and integers of more than 4,300 digits.
Matrices and boxes must be finite numbers within float range. Any malformed graph is one
:class:`InputError` line naming the file and the graph (``train[3] camera '12': ...``), never a
``TypeError`` or ``KeyError``; quoted names are cut to their start and size.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from prago_cli.errors import InputError
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import angle_between
from prago_cli.io.untrusted import decode_utf8, finite_float, first_line, input_error, parse_json, show_str, show_value

__all__ = [
    "ESTIMATE_SOURCES",
    "FORMAT",
    "PoserCamera",
    "PoserEdge",
    "PoserGraph",
    "check_estimate_convention",
    "graph_from_json",
    "graph_to_json",
    "iter_posernet_json",
    "read_posernet_json",
    "write_posernet_json",
]

FORMAT = "prago-posernet-graphs/1"  # value of the top-level "prago" -> "format" key in files prago writes
ESTIMATE_SOURCES = ("feature_5pt", "bb_centre_5pt", "free_keypoint")  # 5-point inputs a file may hold
_SOURCES_WITH_GT = ("ground_truth",) + ESTIMATE_SOURCES
_SPLITS = ("train", "test")
DEFAULT_IMAGE_SIZE = (640, 480)  # 7-Scenes / Kinect; the real files carry no image size

# Rounding on write (decimal places): enough for the statistics, small files (about 6-7 significant digits).
ROTATION_DECIMALS = 7  # rotation entries in [-1, 1]
TRANSLATION_DECIMALS = 6  # metres (unit vectors for 5-point estimates)
INTRINSICS_DECIMALS = 4
INV_INTRINSICS_DECIMALS = 9  # K_i entries are ~1/f ~ 2e-3
BOX_DECIMALS = 1  # pixels

# Convention checks on read
GT_ROT_TOL_DEG = 0.05  # file ground_truth against inv(T_wc_j) T_wc_i
GT_TRANS_TOL = 1e-3  # metres, relative to max(1, |t|)
CONVENTION_MIN_EDGES = 10  # feature_5pt edges with a GT rotation above CONVENTION_MIN_ROT_DEG needed to judge
CONVENTION_MIN_ROT_DEG = 15.0


@dataclass
class PoserCamera:
    """One node: camera pose, intrinsics and the image it stands for."""

    cam_id: str  # key in the JSON ``cameras`` object
    world_from_cam: np.ndarray  # (4, 4) the JSON ``camera_to_world``
    K: np.ndarray  # (3, 3) intrinsics, pixels
    width: int = DEFAULT_IMAGE_SIZE[0]
    height: int = DEFAULT_IMAGE_SIZE[1]
    image_path: str | None = None  # PoserNet's leave-one-scene-out split reads the scene name from it
    extra: dict[str, Any] = field(default_factory=dict)  # other per-camera keys, kept verbatim (depth_path, ...)

    @property
    def cam_from_world(self) -> Rigid3:
        return Rigid3.from_matrix(self.world_from_cam).inverse()


@dataclass
class PoserEdge:
    """A covisible camera pair ``(i, j)``, ``i < j`` (node indices), with its relative poses.

    Every pose is ``cam2_from_cam1`` with 1 = i and 2 = j (maps camera-i coordinates into camera j).
    """

    i: int
    j: int
    pairs: np.ndarray  # (L, 2) int: matched detections, index into detections[i] and detections[j]
    ground_truth: Rigid3  # recomputed from the cameras (metric translation)
    estimates: dict[str, Rigid3] = field(default_factory=dict)  # source -> pose (unit t); absent = missing
    support: dict[str, Any] = field(default_factory=dict)  # ``prago_support``: num_inliers, num_keypoints, ...
    status: dict[str, str] = field(default_factory=dict)  # ``prago_status``: source -> "ok" or why it is missing
    truth: dict[str, Any] = field(default_factory=dict)  # ``prago_truth``: simulator-only facts (not an input)

    @property
    def num_matched_boxes(self) -> int:
        return int(len(self.pairs))


@dataclass
class PoserGraph:
    """One view graph. Node ``k`` is ``cameras[k]`` (the JSON order)."""

    cameras: list[PoserCamera]
    detections: list[np.ndarray]  # per camera (D_k, 4) boxes [x_min, y_min, x_max, y_max]
    covisibility: np.ndarray  # (n, n) int, symmetric
    edges: list[PoserEdge]  # covisible pairs i < j, in (i, j) order
    detection_seq: list[Any] = field(default_factory=list)  # per camera: the ``detection_seq`` value (sequence)
    origin: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)  # ``prago_meta`` (generator settings of this graph)
    missing: dict[str, int] = field(default_factory=dict)  # on read: covisible pairs without this source
    inverted_fallbacks: dict[str, int] = field(default_factory=dict)  # on read: taken from [j][i], inverted

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    def cam_from_world(self) -> list[Rigid3]:
        return [c.cam_from_world for c in self.cameras]

    def edge_arrays(self, source: str) -> tuple[np.ndarray, list[Rigid3], np.ndarray]:
        """Edges that have ``source``: ((E, 2) node pairs, poses, (E,) index into ``self.edges``)."""
        idx = [k for k, e in enumerate(self.edges) if (source == "ground_truth" or source in e.estimates)]
        pairs = np.array([[self.edges[k].i, self.edges[k].j] for k in idx], dtype=np.int64).reshape(-1, 2)
        poses = [self.edges[k].ground_truth if source == "ground_truth" else self.edges[k].estimates[source] for k in idx]
        return pairs, poses, np.array(idx, dtype=np.int64)


# ------------------------------------------------------------------------------------------- algebra


def relative_from_c2w(world_from_cam_i: np.ndarray, world_from_cam_j: np.ndarray) -> Rigid3:
    """``T_ij = inv(T_wc_j) @ T_wc_i``: camera i -> camera j (PoserNet's ``compute_relative_pose``)."""
    Ti, Tj = np.asarray(world_from_cam_i, float), np.asarray(world_from_cam_j, float)
    R = Tj[:3, :3].T @ Ti[:3, :3]
    t = Tj[:3, :3].T @ (Ti[:3, 3] - Tj[:3, 3])
    return Rigid3(R, t)


def _pose_close(a: Rigid3, b: Rigid3) -> bool:
    rot = math.degrees(float(angle_between(a.R, b.R)))
    tr = float(np.linalg.norm(a.t - b.t)) / max(1.0, float(np.linalg.norm(b.t)))
    return rot <= GT_ROT_TOL_DEG and tr <= GT_TRANS_TOL


# ------------------------------------------------------------------------------------------- parsing


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        M = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: expected a {shape[0]}x{shape[1]} matrix of numbers") from None
    if M.shape != shape or not np.all(np.isfinite(M)):
        raise InputError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {M.shape}")
    return M


def _rigid(value: Any, where: str) -> Rigid3:
    M = _matrix(value, (4, 4), where)
    R = M[:3, :3]
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3:
        raise InputError(f"{where}: the 3x3 block is not a rotation")
    return Rigid3(R.copy(), M[:3, 3].copy())


def _box_list(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, list):
        raise InputError(f"{where}: expected a list of [x_min, y_min, x_max, y_max] boxes, got {show_value(value)}")
    try:
        B = np.asarray(value if value else np.zeros((0, 4)), dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        B = np.zeros(0)
    if B.ndim != 2 or B.shape[1] != 4 or not np.all(np.isfinite(B)):
        raise InputError(f"{where}: expected a list of [x_min, y_min, x_max, y_max] boxes of finite numbers")
    return B.reshape(-1, 4)


def _box(value: Any, where: str) -> tuple[float, ...]:
    values = tuple(finite_float(v) for v in value) if isinstance(value, list) else ()
    if len(values) != 4 or any(v is None for v in values):
        raise InputError(f"{where}: expected a box of 4 finite numbers, got {show_value(value)}")
    return values  # type: ignore[return-value]


def _match_rows(matches: list, where: tuple[str, str]) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """``(bb_i, bb_f)`` of each match; ``where`` is the text before and after the match index in messages."""
    rows = []
    for k, m in enumerate(matches):
        if not isinstance(m, dict) or "bb_i" not in m or "bb_f" not in m:
            raise InputError(f"{where[0]}{k}{where[1]}: needs 'bb_i' and 'bb_f' boxes")
        w = f"{where[0]}{k}{where[1]}"
        rows.append((_box(m["bb_i"], w), _box(m["bb_f"], w)))
    return rows


def _split_where(split: str, k: int) -> str:
    return f"{split}[{k}]" if split in _SPLITS else f"{show_str(split)}[{k}]"


def _object(value: Any, where: str, default: Any = None) -> dict:
    """``value`` if it is an object, ``{}`` for null / absent; InputError otherwise."""
    if value is None:
        return {} if default is None else default
    if not isinstance(value, dict):
        raise InputError(f"{where} must be an object, got {show_value(value)}")
    return value


class _BoxIndex:
    """Per-camera detection lists, looked up by exact coordinates (boxes not yet listed are appended)."""

    def __init__(self, boxes: list[np.ndarray]):
        self.boxes = [list(map(tuple, b.tolist())) for b in boxes]
        self.lookup = [{b: k for k, b in reversed(list(enumerate(lst)))} for lst in self.boxes]

    def index(self, cam: int, box: tuple[float, ...]) -> int:
        d = self.lookup[cam]
        if box not in d:
            d[box] = len(self.boxes[cam])
            self.boxes[cam].append(box)
        return d[box]

    def arrays(self) -> list[np.ndarray]:
        return [np.array(lst, dtype=np.float64).reshape(-1, 4) for lst in self.boxes]


def graph_from_json(g: Any, where: str = "graph") -> PoserGraph:
    """One graph object (parsed JSON) -> :class:`PoserGraph` (the reader of ``methods.md`` 1.8).

    Raises :class:`InputError` (without a path: the caller adds the file) for any malformed graph.
    """
    try:
        return _graph_from_json(g, where)
    except InputError as err:
        raise input_error(err.message) from None
    except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError, RecursionError) as err:
        # a structure none of the checks below foresaw: still one line naming the graph
        detail = first_line(str(err))[:80]
        raise input_error(f"{where}: malformed graph ({type(err).__name__}{': ' + detail if detail else ''})") from None


def _graph_from_json(g: Any, where: str) -> PoserGraph:
    if not isinstance(g, dict) or not isinstance(g.get("cameras"), dict):
        raise InputError(f"{where}: a graph needs a 'cameras' object")
    cam_ids = list(g["cameras"].keys())  # JSON order = node order
    n = len(cam_ids)
    if n == 0:
        raise InputError(f"{where}: no cameras")
    node = {cid: k for k, cid in enumerate(cam_ids)}
    cameras: list[PoserCamera] = []
    for cid in cam_ids:
        c = g["cameras"][cid]
        w = f"{where} camera {show_str(cid)}"
        if not isinstance(c, dict):
            raise InputError(f"{w}: expected an object")
        if "camera_to_world" not in c or "K" not in c:
            raise InputError(f"{w}: needs 'camera_to_world' and 'K'")
        T = _rigid(c["camera_to_world"], f"{w} camera_to_world").matrix()
        K = _matrix(c["K"], (3, 3), f"{w} K")
        size = c.get("image_size", DEFAULT_IMAGE_SIZE)
        if not (isinstance(size, (list, tuple)) and len(size) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 1 << 31 for v in size)):
            raise InputError(f"{w}: 'image_size' must be [width, height] positive integers, got {show_value(size)}")
        if "image_path" in c and c["image_path"] is not None and not isinstance(c["image_path"], str):
            raise InputError(f"{w}: 'image_path' must be a string, got {show_value(c['image_path'])}")
        _object(c.get("matches"), f"{w} 'matches'")
        extra = {k: v for k, v in c.items() if k not in ("camera_to_world", "K", "K_i", "matches", "image_path", "image_size")}
        cameras.append(PoserCamera(str(cid), T, K, int(size[0]), int(size[1]), c.get("image_path"), extra))

    det = g.get("detections") or {}
    if not isinstance(det, dict):
        raise InputError(f"{where}: 'detections' must be an object")
    cov = det.get("covisibility")
    if cov is None:
        raise InputError(f"{where}: 'detections' has no 'covisibility' matrix")
    try:
        cov = np.asarray(cov, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: covisibility must be an {n}x{n} matrix of numbers") from None
    if cov.shape != (n, n):
        raise InputError(f"{where}: covisibility is {cov.shape}, but the graph has {n} cameras")
    if not np.all(np.isfinite(cov)):
        raise InputError(f"{where}: covisibility must be finite numbers")
    covisible = cov > 0.5
    covisible = covisible | covisible.T

    # Detections per camera: detection_bb + detection_cam when present, then any box met in 'matches'.
    per_cam = [np.zeros((0, 4)) for _ in range(n)]
    seq: list[Any] = [None] * n
    bb = det.get("detection_bb")
    dcam = det.get("detection_cam")
    if bb is not None and dcam is not None:
        bb = _box_list(bb, f"{where} detection_bb")
        if not isinstance(dcam, list):
            raise InputError(f"{where}: detection_cam must be a list of camera ids, got {show_value(dcam)}")
        if len(dcam) != len(bb):
            raise InputError(f"{where}: detection_bb has {len(bb)} boxes but detection_cam {len(dcam)} entries")
        dseq = det.get("detection_seq") or [None] * len(bb)
        if not isinstance(dseq, list):
            raise InputError(f"{where}: detection_seq must be a list, got {show_value(dseq)}")
        lists: list[list] = [[] for _ in range(n)]
        for k, (box, cid) in enumerate(zip(bb, dcam)):
            if not isinstance(cid, (str, int)) or isinstance(cid, bool) or str(cid) not in node:
                raise InputError(f"{where}: detection {k} belongs to unknown camera {show_value(cid)}")
            lists[node[str(cid)]].append(box)
            if k < len(dseq) and seq[node[str(cid)]] is None:
                seq[node[str(cid)]] = dseq[k]
        per_cam = [np.array(lst).reshape(-1, 4) for lst in lists]
    boxes = _BoxIndex(per_cam)

    # Matched detection pairs of every covisible pair, from cameras[id_i].matches[id_j] (bb_i in i, bb_f in j).
    pair_lists: dict[tuple[int, int], list[tuple[int, int]]] = {}
    match_lists: dict[tuple[int, int], tuple[list, tuple[str, str]]] = {}
    for a, cid in enumerate(cam_ids):
        for other, lst in (g["cameras"][cid].get("matches") or {}).items():
            w = f"{where} camera {show_str(cid)}"
            if other not in node:
                raise InputError(f"{w}: matches refer to unknown camera {show_str(other)}")
            if not isinstance(lst, list):
                raise InputError(f"{w}: matches with {show_str(other)} must be a list, got {show_value(lst)}")
            match_lists[(a, node[other])] = (lst, (f"{w} match ", f" with {show_str(other)}"))
    # the reverse lists repeat the same pairs swapped; the forward list (i < j) is authoritative
    for (a, b), (lst, w) in match_lists.items():
        if a < b:
            pair_lists[(a, b)] = [(boxes.index(a, bi), boxes.index(b, bf)) for bi, bf in _match_rows(lst, w)]
    for (a, b), (lst, w) in match_lists.items():  # pairs listed only in the reverse direction
        if a > b and (b, a) not in pair_lists:
            pair_lists[(b, a)] = [(boxes.index(b, bf), boxes.index(a, bi)) for bi, bf in _match_rows(lst, w)]

    rel = g.get("relative_poses") or {}
    if not isinstance(rel, dict):
        raise InputError(f"{where}: 'relative_poses' must be an object")
    missing = {s: 0 for s in _SOURCES_WITH_GT}
    fallbacks = {s: 0 for s in _SOURCES_WITH_GT}
    edges: list[PoserEdge] = []
    for i in range(n):
        for j in range(i + 1, n):
            if not covisible[i, j]:
                continue
            ci, cj = cam_ids[i], cam_ids[j]
            fwd = _object(rel.get(ci), f"{where} relative_poses[{show_str(ci)}]").get(cj)
            bwd = _object(rel.get(cj), f"{where} relative_poses[{show_str(cj)}]").get(ci)
            gt = relative_from_c2w(cameras[i].world_from_cam, cameras[j].world_from_cam)
            w = f"{where} relative_poses[{show_str(ci)}][{show_str(cj)}]"
            est: dict[str, Rigid3] = {}
            for src in _SOURCES_WITH_GT:
                if isinstance(fwd, dict) and src in fwd and fwd[src] is not None:
                    pose = _rigid(fwd[src], f"{w}[{src!r}]")
                elif isinstance(bwd, dict) and src in bwd and bwd[src] is not None:
                    pose = _rigid(bwd[src], f"{where} relative_poses[{show_str(cj)}][{show_str(ci)}][{src!r}]").inverse()
                    if src != "ground_truth":
                        pose = Rigid3(pose.R, pose.t / max(float(np.linalg.norm(pose.t)), 1e-300))
                    fallbacks[src] += 1
                else:
                    if src in ESTIMATE_SOURCES[:2] or src == "ground_truth":  # free_keypoint is optional
                        missing[src] += 1
                    continue
                if src == "ground_truth":
                    _check_ground_truth(pose, gt, w)
                else:
                    est[src] = pose
            entry = fwd if isinstance(fwd, dict) else (bwd if isinstance(bwd, dict) else {})
            rows = pair_lists.get((i, j), [])
            edges.append(PoserEdge(
                i=i, j=j, pairs=np.array(rows, dtype=np.int64).reshape(-1, 2), ground_truth=gt, estimates=est,
                support=dict(_object(entry.get("prago_support"), f"{w} 'prago_support'")),
                status=dict(_object(entry.get("prago_status"), f"{w} 'prago_status'")),
                truth=dict(_object(entry.get("prago_truth"), f"{w} 'prago_truth'")),
            ))
    return PoserGraph(
        cameras=cameras, detections=boxes.arrays(), covisibility=np.rint(cov).astype(np.int64), edges=edges,
        detection_seq=seq, origin=g.get("origin"), meta=dict(_object(g.get("prago_meta"), f"{where} 'prago_meta'")),
        missing={k: v for k, v in missing.items() if v}, inverted_fallbacks={k: v for k, v in fallbacks.items() if v},
    )


def _check_ground_truth(file_gt: Rigid3, gt: Rigid3, where: str) -> None:
    if _pose_close(file_gt, gt):
        return
    if _pose_close(file_gt, gt.inverse()):
        raise InputError(
            f"{where}: 'ground_truth' is inv(T_wc_i) T_wc_j (camera j -> camera i), the inverse of PoserNet's "
            "convention inv(T_wc_j) T_wc_i: this file stores relative poses the other way round"
        )
    rot = math.degrees(float(angle_between(file_gt.R, gt.R)))
    raise InputError(
        f"{where}: 'ground_truth' disagrees with the cameras' camera_to_world (rotation off by {rot:.2f} deg): "
        "not a PoserNet graph, or camera_to_world is not camera-to-world"
    )


def check_estimate_convention(graphs: Iterable[PoserGraph], source: str = "feature_5pt", where: str = "file") -> dict[str, float]:
    """Median rotation error of ``source`` against GT as stored and inverted; raises if inverted fits better.

    Only edges whose GT rotation exceeds ``CONVENTION_MIN_ROT_DEG`` count (for small rotations a pose and
    its inverse are alike); with fewer than ``CONVENTION_MIN_EDGES`` such edges nothing is judged.
    """
    direct, inverse = [], []
    for g in graphs:
        for e in g.edges:
            p = e.estimates.get(source)
            if p is None or math.degrees(float(angle_between(e.ground_truth.R, np.eye(3)))) < CONVENTION_MIN_ROT_DEG:
                continue
            direct.append(float(angle_between(p.R, e.ground_truth.R)))
            inverse.append(float(angle_between(p.R.T, e.ground_truth.R)))
    out = {"num_edges": len(direct), "median_deg": math.degrees(float(np.median(direct))) if direct else float("nan"),
           "median_inverted_deg": math.degrees(float(np.median(inverse))) if inverse else float("nan")}
    if len(direct) >= CONVENTION_MIN_EDGES and out["median_inverted_deg"] < out["median_deg"]:
        raise InputError(
            f"{where}: {source} rotations fit the ground truth better inverted (median {out['median_inverted_deg']:.1f} deg) "
            f"than as stored ({out['median_deg']:.1f} deg): the estimates are stored camera j -> camera i"
        )
    return out


# ------------------------------------------------------------------------------------------- reading


def _open_text(path: Path):
    if not path.exists():
        raise InputError("graph file does not exist", path=path)
    if path.is_dir():
        raise InputError("is a directory, expected a PoserNet graph JSON file", path=path)
    try:
        return open(path, encoding="utf-8-sig")
    except OSError as err:
        raise InputError(f"cannot read graph file: {err.strerror or err}", path=path) from None


def _streamable(path: Path) -> bool:
    """Whether the file has the one-graph-per-line layout of :func:`write_posernet_json`."""
    with _open_text(path) as f:
        first = f.readline(1 << 16)
        second = f.readline(4096).strip()
    head = first.strip()
    return (head.startswith('{"prago":') and head.endswith("},") and FORMAT in head
            and second.startswith('"') and second.endswith("["))


def iter_posernet_json(path: Path, splits: Iterable[str] | None = None) -> Iterator[tuple[str, int, PoserGraph]]:
    """Yield ``(split, index, graph)`` for every graph of the file, split by split.

    Files written by :func:`write_posernet_json` are streamed line by line (constant memory); any other
    file is parsed whole. ``splits`` restricts the splits read (default: all).
    No file-level convention check here: :func:`read_posernet_json` does it.
    """
    path = Path(path)
    wanted = None if splits is None else set(splits)
    try:
        if _streamable(path):
            yield from _iter_streamed(path, wanted)
            return
    except UnicodeDecodeError as err:
        raise InputError(f"not UTF-8 text (invalid byte at offset {err.start:,})", path=path) from None
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read graph file: {err.strerror or err}", path=path) from None
    doc = parse_json(decode_utf8(data, path, "graph file"), path, "the graph file")
    del data
    if not isinstance(doc, dict) or not any(isinstance(doc.get(s), list) for s in doc if s != "prago"):
        raise InputError("expected an object with 'train' and/or 'test' lists of graphs", path=path)
    for split, graphs in doc.items():
        if split == "prago" or not isinstance(graphs, list) or (wanted is not None and split not in wanted):
            continue
        for k, g in enumerate(graphs):
            try:
                graph = graph_from_json(g, _split_where(split, k))
            except InputError as err:
                raise input_error(err.message, path=path) from None
            yield split, k, graph


def _iter_streamed(path: Path, wanted: set[str] | None) -> Iterator[tuple[str, int, PoserGraph]]:
    split, k = None, 0
    with _open_text(path) as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if lineno == 1 or not s or s in ("]", "],", "}", "]}"):
                continue
            if s.startswith('"') and s.endswith("["):  # '"train": ['
                name = s[:-1].rstrip()
                split, k = parse_json(name[:-1] if name.endswith(":") else name, path, "the graph file", lineno), 0
                if not isinstance(split, str):
                    raise InputError(f"line {lineno:,}: expected a split name such as \"train\": [", path=path)
                continue
            if split is None:
                raise InputError(f"line {lineno:,}: graph outside a split", path=path)
            if wanted is None or split in wanted:
                g = parse_json(s.rstrip(","), path, "the graph file", lineno)
                try:
                    graph = graph_from_json(g, _split_where(split, k))
                except InputError as err:
                    raise input_error(err.message, path=path) from None
                yield split, k, graph
            k += 1


def read_header(path: Path) -> dict[str, Any]:
    """The top-level ``prago`` object of a file prago wrote ({} for other files)."""
    path = Path(path)
    if not _streamable(path):
        return {}
    with _open_text(path) as f:
        first = f.readline().strip().rstrip(",")
    try:
        header = parse_json(first + "}", path, "the header line")
    except InputError as err:
        raise input_error(f"malformed prago header line ({err.message})", path=path) from None
    if not isinstance(header, dict) or not isinstance(header.get("prago"), dict):
        raise InputError("malformed prago header line", path=path)
    return header["prago"]


def read_posernet_json(path: Path, splits: Iterable[str] | None = None, check_estimates: bool = True) -> dict[str, list[PoserGraph]]:
    """All graphs of a PoserNet JSON file, ``{split: [graph, ...]}`` in file order.

    Raises :class:`InputError` for a missing or malformed file, an inverted or inconsistent
    ``ground_truth``, or (``check_estimates``) ``feature_5pt`` entries stored the other way round.
    """
    out: dict[str, list[PoserGraph]] = {}
    for split, _k, g in iter_posernet_json(path, splits):
        out.setdefault(split, []).append(g)
    if check_estimates:
        check_estimate_convention((g for gs in out.values() for g in gs), "feature_5pt", where=str(path))
    return out


# ------------------------------------------------------------------------------------------- writing


def _round_pose(M: np.ndarray) -> list[list[float]]:
    M = np.array(M, dtype=np.float64, copy=True)
    M[:3, :3] = np.round(M[:3, :3], ROTATION_DECIMALS)
    M[:3, 3] = np.round(M[:3, 3], TRANSLATION_DECIMALS)
    M[3] = [0.0, 0.0, 0.0, 1.0]
    return (M + 0.0).tolist()  # + 0.0 turns -0.0 into 0.0


def _round(x: np.ndarray, decimals: int) -> list:
    return (np.round(np.asarray(x, dtype=np.float64), decimals) + 0.0).tolist()


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            return None
        return float(f"{f:.6g}")
    return v


def graph_to_json(g: PoserGraph) -> dict[str, Any]:
    """:class:`PoserGraph` -> PoserNet graph object (numbers rounded; see the ``*_DECIMALS`` constants)."""
    n = g.num_cameras
    ids = [c.cam_id for c in g.cameras]
    if len(set(ids)) != n:
        raise ValueError("camera ids must be unique")
    boxes = [np.round(np.asarray(b, float).reshape(-1, 4), BOX_DECIMALS) + 0.0 for b in g.detections]
    cams: dict[str, Any] = {}
    c2w = [np.array(_round_pose(c.world_from_cam)) for c in g.cameras]  # GT below comes from the rounded poses
    for c, T in zip(g.cameras, c2w):
        K = np.asarray(c.K, float)
        entry: dict[str, Any] = {
            "camera_to_world": (T + 0.0).tolist(),
            "K": _round(K, INTRINSICS_DECIMALS),
            "K_i": _round(np.linalg.inv(np.round(K, INTRINSICS_DECIMALS)), INV_INTRINSICS_DECIMALS),
        }
        if c.image_path is not None:
            entry["image_path"] = c.image_path
        if (c.width, c.height) != DEFAULT_IMAGE_SIZE:
            entry["image_size"] = [int(c.width), int(c.height)]
        entry.update(_jsonable(c.extra))
        entry["matches"] = {}
        cams[c.cam_id] = entry
    offsets = np.r_[0, np.cumsum([len(b) for b in boxes])]
    sparse: list[list[int]] = []
    rel: dict[str, dict[str, Any]] = {}
    for e in g.edges:
        if not (0 <= e.i < e.j < n):
            raise ValueError(f"edge ({e.i}, {e.j}) must have 0 <= i < j < {n}")
        bi, bj = boxes[e.i][e.pairs[:, 0]].tolist(), boxes[e.j][e.pairs[:, 1]].tolist()
        cams[ids[e.i]]["matches"][ids[e.j]] = [{"bb_i": a, "bb_f": b} for a, b in zip(bi, bj)]
        cams[ids[e.j]]["matches"][ids[e.i]] = [{"bb_i": b, "bb_f": a} for a, b in zip(bi, bj)]
        sparse += [[int(offsets[e.i] + a), int(offsets[e.j] + b)] for a, b in e.pairs.tolist()]
        gt = relative_from_c2w(c2w[e.i], c2w[e.j])
        entry = {"ground_truth": _round_pose(gt.matrix())}
        for src in ESTIMATE_SOURCES:
            if src in e.estimates:
                entry[src] = _round_pose(e.estimates[src].matrix())
        if e.support:
            entry["prago_support"] = _jsonable(e.support)
        if e.status:
            entry["prago_status"] = dict(e.status)
        if e.truth:
            entry["prago_truth"] = _jsonable(e.truth)
        rel.setdefault(ids[e.i], {})[ids[e.j]] = entry
    seq = list(g.detection_seq) + [None] * (n - len(g.detection_seq))
    det = {
        "detection_bb": [b for bk in boxes for b in bk.tolist()],
        "box_matches_sparse": sparse,
        "detection_cam": [ids[k] for k in range(n) for _ in range(len(boxes[k]))],
        "detection_seq": [_jsonable(seq[k]) for k in range(n) for _ in range(len(boxes[k]))],
        "covisibility": np.asarray(g.covisibility, dtype=np.int64).tolist(),
    }
    out: dict[str, Any] = {"cameras": cams, "detections": det, "relative_poses": rel}
    if g.origin is not None:
        out["origin"] = _jsonable(g.origin)
    if g.meta:
        out["prago_meta"] = _jsonable(g.meta)
    return out


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def write_posernet_json(
    path: Path,
    splits: dict[str, Iterable[PoserGraph]],
    header: dict[str, Any] | None = None,
    overwrite: bool = False,
    on_graph: Any = None,
) -> dict[str, int]:
    """Write ``{split: graphs}`` as PoserNet JSON, one graph per line, streaming (graphs may be generators).

    The file is written to a temporary name beside ``path`` and renamed at the end (atomic). ``header`` goes
    under the top-level ``prago`` key (with ``format``). ``on_graph(split, index)`` is called after each
    graph. Returns the number of graphs written per split.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        from prago_cli.errors import OutputExistsError

        raise OutputExistsError("output already exists (pass --overwrite to replace it)", path=path)
    head = {"format": FORMAT, **_jsonable(header or {})}
    counts: dict[str, int] = {}
    parent = path.parent if str(path.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write('{"prago":' + _dumps(head) + ",\n")
            names = list(splits)
            for s_idx, split in enumerate(names):
                f.write(_dumps(str(split)) + ": [\n")
                count = 0
                for g in splits[split]:
                    if count:
                        f.write(",\n")
                    f.write(_dumps(graph_to_json(g)))
                    count += 1
                    if on_graph is not None:
                        on_graph(split, count - 1)
                f.write("\n]" + ("," if s_idx + 1 < len(names) else "") + "\n")
                counts[split] = count
            f.write("}\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return counts
