"""Statistics of a PoserNet graph file: graph shape, boxes, and 5-point errors against ground truth.

:class:`GraphStats` accumulates graph by graph (a 21,000-graph file streams through in constant memory
apart from one float per edge); :meth:`GraphStats.result` returns a JSON-ready dict:

* ``num_graphs``, ``cameras_per_graph``, ``edges_per_graph`` (covisible pairs), ``single_component_share``
  (graphs whose covisibility graph is connected) and ``components_per_graph``;
* ``boxes_per_image``, ``matched_per_edge`` (matched detections of a covisible pair);
* per estimate source (``feature_5pt``, ``bb_centre_5pt``): ``num_edges`` (with an estimate), ``missing`` (and
  why, from ``prago_status``), the rotation error ``d(R_est, R_gt)`` over edges (median, quartiles, p90,
  ``share_above_30``, ``share_above_150``), the translation-direction error (angle between unit
  ``t_est`` and ``t_gt``, not folded: a sign flip is 180), and PoserNet's per-graph metric (median over
  graphs of the per-graph mean error);
* ``support``: inliers and keypoints per edge (when the file has ``prago_support``);
* ``families``, ``regimes``: graph counts from ``prago_meta``.

Errors are in degrees. :func:`box_statistics` describes sets of boxes (count, size, aspect, overlap), for
comparing synthetic boxes with real ones; :func:`plot_histograms` draws histograms like Fig. 3 of the
paper (natural and logarithmic counts of edge-wise orientation errors).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from prago_cli.errors import InputError
from prago_cli.geometry.rotations import angle_between
from prago_cli.lab.posernet_json import CONVENTION_MIN_EDGES, CONVENTION_MIN_ROT_DEG, PoserGraph

__all__ = ["GraphStats", "box_statistics", "graph_statistics", "plot_histograms"]

SOURCES = ("feature_5pt", "bb_centre_5pt")
HIST_BIN_DEG = 5.0  # histogram bin width (0-180 degrees)


def _q(x: Sequence[float], qs: Sequence[float] = (10, 25, 50, 75, 90)) -> dict[str, float | None]:
    a = np.asarray(x, dtype=np.float64)
    if len(a) == 0:
        return {f"p{int(q)}": None for q in qs}
    return {f"p{int(q)}": float(np.percentile(a, q)) for q in qs}


def _summary(x: Sequence[float]) -> dict[str, float | None]:
    a = np.asarray(x, dtype=np.float64)
    out: dict[str, float | None] = {"mean": float(a.mean()) if len(a) else None}
    out.update(_q(a))
    out["min"] = float(a.min()) if len(a) else None
    out["max"] = float(a.max()) if len(a) else None
    return out


def _components(n: int, edges: Iterable[tuple[int, int]]) -> int:
    """Number of connected components."""
    from prago_cli.stages.view_graph import connected_components

    return len(connected_components(n, edges))


class GraphStats:
    """Streaming accumulator of :func:`graph_statistics`."""

    def __init__(self, sources: Sequence[str] = SOURCES):
        self.sources = tuple(sources)
        self.n_graphs = 0
        self.cams: list[int] = []
        self.edges: list[int] = []
        self.components: list[int] = []
        self.boxes: list[int] = []
        self.matched: list[int] = []
        self.rot = {s: [] for s in self.sources}
        self.rot_inverted = {s: [] for s in self.sources}  # for the convention check
        self.gt_rot: list[float] = []
        self.trans = {s: [] for s in self.sources}
        self.graph_rot = {s: [] for s in self.sources}
        self.graph_trans = {s: [] for s in self.sources}
        self.missing = {s: Counter() for s in self.sources}
        self.inliers: list[int] = []
        self.keypoints: list[int] = []
        self.families: Counter = Counter()
        self.regimes: Counter = Counter()
        self.edge_rot_gt = {s: [] for s in self.sources}  # GT rotation of each edge with an estimate

    def add(self, g: PoserGraph) -> None:
        self.n_graphs += 1
        n = g.num_cameras
        self.cams.append(n)
        self.edges.append(len(g.edges))
        self.components.append(_components(n, ((e.i, e.j) for e in g.edges)))
        self.boxes.extend(len(d) for d in g.detections)
        if g.meta:
            self.families[str(g.meta.get("family", "?"))] += 1
            self.regimes[str(g.meta.get("regime", "?"))] += 1
        for e in g.edges:
            self.matched.append(e.num_matched_boxes)
            if "num_inliers" in e.support:
                self.inliers.append(int(e.support["num_inliers"]))
            if "num_keypoints" in e.support:
                self.keypoints.append(int(e.support["num_keypoints"]))
        for s in self.sources:
            rs, ts = [], []
            for e in g.edges:
                p = e.estimates.get(s)
                if p is None:
                    self.missing[s][e.status.get(s, "missing")] += 1
                    continue
                gt = e.ground_truth
                r = math.degrees(float(angle_between(p.R, gt.R)))
                rs.append(r)
                self.rot_inverted[s].append(math.degrees(float(angle_between(p.R.T, gt.R))))
                self.edge_rot_gt[s].append(math.degrees(float(angle_between(gt.R, np.eye(3)))))
                nt, ng = float(np.linalg.norm(p.t)), float(np.linalg.norm(gt.t))
                if nt > 1e-12 and ng > 1e-12:
                    ts.append(math.degrees(math.acos(float(np.clip(p.t @ gt.t / (nt * ng), -1.0, 1.0)))))
                else:
                    ts.append(180.0)
            self.rot[s].extend(rs)
            self.trans[s].extend(ts)
            if rs:
                self.graph_rot[s].append(float(np.mean(rs)))
                self.graph_trans[s].append(float(np.mean(ts)))

    def check_convention(self, where: str = "file") -> None:
        """Raise :class:`InputError` when ``feature_5pt`` rotations fit the GT better inverted (see the reader)."""
        s = "feature_5pt"
        if s not in self.sources:
            return
        big = np.asarray(self.edge_rot_gt[s]) >= CONVENTION_MIN_ROT_DEG
        d = np.asarray(self.rot[s])[big]
        inv = np.asarray(self.rot_inverted[s])[big]
        if len(d) >= CONVENTION_MIN_EDGES and np.median(inv) < np.median(d):
            raise InputError(f"{s} rotations fit the ground truth better inverted (median {np.median(inv):.1f} deg) than as "
                             f"stored ({np.median(d):.1f} deg): the estimates are stored camera j -> camera i", path=where)

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "num_graphs": self.n_graphs,
            "cameras_per_graph": _summary(self.cams),
            "edges_per_graph": _summary(self.edges),
            "edges_per_graph_hist": {str(k): v for k, v in sorted(Counter(self.edges).items())},
            "single_component_share": float(np.mean(np.asarray(self.components) == 1)) if self.components else None,
            "components_per_graph": _summary(self.components),
            "boxes_per_image": _summary(self.boxes),
            "matched_per_edge": _summary(self.matched),
            "sources": {},
        }
        for s in self.sources:
            r = np.asarray(self.rot[s])
            t = np.asarray(self.trans[s])
            n_missing = int(sum(self.missing[s].values()))
            out["sources"][s] = {
                "num_edges": int(len(r)),
                "missing": n_missing,
                "missing_share": n_missing / max(1, n_missing + len(r)),
                "missing_reasons": dict(self.missing[s]),
                "rot_err_deg": {**_q(r), "median": float(np.median(r)) if len(r) else None,
                                "mean": float(r.mean()) if len(r) else None},
                "rot_share_above_30": float(np.mean(r > 30.0)) if len(r) else None,
                "rot_share_above_150": float(np.mean(r > 150.0)) if len(r) else None,
                "trans_err_deg": {**_q(t), "median": float(np.median(t)) if len(t) else None},
                "trans_share_above_90": float(np.mean(t > 90.0)) if len(t) else None,
                "graph_mean_rot_err_deg_median": float(np.median(self.graph_rot[s])) if self.graph_rot[s] else None,
                "graph_mean_trans_err_deg_median": float(np.median(self.graph_trans[s])) if self.graph_trans[s] else None,
                "rot_hist": np.histogram(r, bins=int(180 / HIST_BIN_DEG), range=(0.0, 180.0))[0].tolist(),
                "trans_hist": np.histogram(t, bins=int(180 / HIST_BIN_DEG), range=(0.0, 180.0))[0].tolist(),
            }
        out["hist_bin_deg"] = HIST_BIN_DEG
        if self.inliers:
            out["support"] = {"num_inliers": _summary(self.inliers), "num_keypoints": _summary(self.keypoints)}
        if self.families:
            out["families"] = dict(sorted(self.families.items()))
            out["regimes"] = dict(sorted(self.regimes.items()))
        out["definitions"] = {
            "edges_per_graph": "covisible camera pairs per graph (covisibility > 0.5)",
            "rot_err_deg": "per edge, angle between the estimated and the ground-truth rotation of cam_j_from_cam_i",
            "trans_err_deg": "per edge, angle between the estimated and the ground-truth translation direction (0-180, not folded)",
            "graph_mean_rot_err_deg_median": "PoserNet's metric: median over graphs of the per-graph mean edge rotation error",
            "missing": "covisible pairs without this estimate (5-point failure or too few points)",
        }
        return out

    def errors(self, source: str = "feature_5pt") -> tuple[np.ndarray, np.ndarray]:
        """Per-edge rotation and translation-direction errors (degrees) of ``source``."""
        return np.asarray(self.rot[source]), np.asarray(self.trans[source])


def graph_statistics(graphs: Iterable[PoserGraph], sources: Sequence[str] = SOURCES) -> dict[str, Any]:
    """Statistics of ``graphs`` (see the module docstring)."""
    acc = GraphStats(sources)
    for g in graphs:
        acc.add(g)
    return acc.result()


# ------------------------------------------------------------------------------------------- boxes


def box_statistics(boxes: Sequence[np.ndarray], sizes: Sequence[tuple[int, int]]) -> dict[str, Any]:
    """Count, relative size, aspect and overlap of the boxes of several images.

    Args:
        boxes: per image (K, 4) boxes ``[x_min, y_min, x_max, y_max]``.
        sizes: per image ``(width, height)``.

    Returns a JSON-ready dict: ``count`` per image, ``width_frac`` / ``height_frac`` (box size over image
    size), ``area_frac``, ``aspect`` (w / h), ``max_iou`` (each box's largest IoU with another box of its
    image), ``nested_share`` (share of boxes at least 90 % inside another box, or containing one at 90 %).
    """
    cnt, wf, hf, af, asp, miou, nested = [], [], [], [], [], [], []
    for b, (W, H) in zip(boxes, sizes):
        b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
        cnt.append(len(b))
        if len(b) == 0:
            continue
        w = np.maximum(b[:, 2] - b[:, 0], 1e-9)
        h = np.maximum(b[:, 3] - b[:, 1], 1e-9)
        wf += (w / W).tolist()
        hf += (h / H).tolist()
        af += (w * h / (W * H)).tolist()
        asp += (w / h).tolist()
        if len(b) > 1:
            x1 = np.maximum(b[:, None, 0], b[None, :, 0])
            y1 = np.maximum(b[:, None, 1], b[None, :, 1])
            x2 = np.minimum(b[:, None, 2], b[None, :, 2])
            y2 = np.minimum(b[:, None, 3], b[None, :, 3])
            inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
            a = w * h
            iou = inter / (a[:, None] + a[None, :] - inter)
            np.fill_diagonal(iou, 0.0)
            cont = inter / np.minimum(a[:, None], a[None, :])
            np.fill_diagonal(cont, 0.0)
            miou += iou.max(1).tolist()
            nested += (cont > 0.9).any(1).tolist()
        else:
            miou.append(0.0)
            nested.append(False)
    return {
        "num_images": len(cnt),
        "count": _summary(cnt),
        "width_frac": _summary(wf),
        "height_frac": _summary(hf),
        "area_frac": _summary(af),
        "aspect": _summary(asp),
        "max_iou": _summary(miou),
        "nested_share": float(np.mean(nested)) if nested else None,
    }


# ------------------------------------------------------------------------------------------- plots


def plot_histograms(stats: dict[str, Any], path: Path, title: str | None = None) -> Path:
    """Histograms of edge-wise errors like the paper's Fig. 3: rotation (natural and log counts) and translation.

    ``stats`` is a :meth:`GraphStats.result`. Needs matplotlib (``pip install prago[plot]``).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("--plot needs matplotlib (pip install 'prago[plot]')") from None
    bw = float(stats.get("hist_bin_deg", HIST_BIN_DEG))
    srcs = [s for s in stats["sources"] if stats["sources"][s]["num_edges"]]
    fig, axes = plt.subplots(3, max(1, len(srcs)), figsize=(5.2 * max(1, len(srcs)), 9.5), squeeze=False)
    edges = np.arange(0.0, 180.0 + bw, bw)
    for c, s in enumerate(srcs):
        st = stats["sources"][s]
        rh = np.asarray(st["rot_hist"])
        th = np.asarray(st["trans_hist"])
        for r, (h, log, what) in enumerate(((rh, False, "orientation"), (rh, True, "orientation"), (th, False, "translation direction"))):
            ax = axes[r][c]
            ax.bar(edges[:-1], h, width=bw, align="edge", color="#3b75af" if what == "orientation" else "#e08a2c",
                   edgecolor="white", linewidth=0.3)
            if log:
                ax.set_yscale("log")
            ax.set_xlim(0, 180)
            ax.set_xticks(range(0, 181, 30))
            ax.set_xlabel(f"{what} error (deg)")
            ax.set_ylabel("edges (log)" if log else "edges")
            if r == 0:
                med = st["rot_err_deg"]["median"]
                ax.set_title(f"{s}: {st['num_edges']} edges, median {med:.1f} deg\n"
                             f">30: {100 * st['rot_share_above_30']:.1f} %, >150: {100 * st['rot_share_above_150']:.1f} %", fontsize=9)
    fig.suptitle(title or f"{stats['num_graphs']} graphs, {stats['edges_per_graph']['mean']:.1f} edges per graph", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    try:
        fig.savefig(path, dpi=110)
    except OSError as err:
        raise InputError(f"cannot write the plot: {err.strerror or err}", path=path) from None
    finally:
        plt.close(fig)
    return path
