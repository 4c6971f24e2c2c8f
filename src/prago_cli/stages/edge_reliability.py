"""Stage 4b: edge reliability: for every estimated pair, the probability that its relative rotation is within
5 deg of the truth, from what the run knows before the view graph is built.

Inputs (:func:`pair_features`), per pair with a 5-point pose that the view graph could use (status ``ok`` or
``few_inliers``): its support (5-point inliers, inlier ratio, putative matches, matched boxes, median
triangulation angle), the inliers against the strongest pair of the run, and the rotation triangles through it
among those pairs (smallest cycle error, how many agree within :data:`CONSISTENT_DEG`, how many there are).

The model (:class:`ReliabilityParams`, :func:`predict`) is a small perceptron ensemble trained by
``prago train-edges`` (:mod:`prago_cli.lab.edge_train`) on real graphs, evaluated here in numpy (no torch).
:func:`judge_pairs`, the stage, sets each judged pair's ``reliability`` (the rotation averaging multiplies its
inlier weight by it) and, through :func:`drop_unreliable`, marks the unreliable bridges between reliable parts
``unreliable`` so that the view graph and the averaging leave them out. ``prago run`` runs it under
``networks.edges`` (off by default; docs/networks.md says why).

Entry points: :func:`judge_pairs`, :func:`pair_features`, :func:`features_from_arrays`, :func:`predict`,
:func:`drop_unreliable`, :func:`load_params`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prago_cli.stages.confidence import CONSISTENT_DEG, _cycle_errors
from prago_cli.types import PairGeometry

PAIR_FEATURES = 11
UNRELIABLE = "unreliable"  # PairGeometry.status of a pair the model dropped
USABLE_STATUSES = ("ok", "few_inliers")
WEIGHTS_FILE = "edge_reliability.npz"


def _lg(x, scale: float) -> np.ndarray:
    return np.log1p(np.maximum(np.asarray(x, dtype=np.float64), 0.0)) / scale


def candidate_pairs(pairs: dict[tuple[int, int], PairGeometry]) -> list[tuple[int, int]]:
    """The pairs the model judges: a 5-point pose and a status the view graph may use (sorted)."""
    return sorted(p for p, g in pairs.items() if g.cam2_from_cam1 is not None and g.status in USABLE_STATUSES)


def pair_features(n: int, pairs: dict[tuple[int, int], PairGeometry]) -> tuple[list[tuple[int, int]], np.ndarray]:
    """(the judged pairs, (E, PAIR_FEATURES) float32 features), ``n`` the number of images (indices < n)."""
    keys = candidate_pairs(pairs)
    gs = [pairs[p] for p in keys]
    x = features_from_arrays(
        n, np.array(keys, dtype=np.int64).reshape(-1, 2), np.array([g.cam2_from_cam1.R for g in gs], dtype=np.float64).reshape(-1, 3, 3),
        np.array([[g.num_inliers, g.num_used, g.num_matches, len(g.box_matches), g.median_tri_angle_deg] for g in gs], dtype=np.float64).reshape(-1, 5))
    return keys, x


def features_from_arrays(n: int, edge_index: np.ndarray, R_rel: np.ndarray, support: np.ndarray) -> np.ndarray:
    """(E, PAIR_FEATURES) float32 features of the pairs ``edge_index`` (E, 2), ``i < j`` and below ``n``, with
    their ``cam2_from_cam1`` rotations ``R_rel`` (E, 3, 3) and ``support`` (E, 5): 5-point inliers, matches given to
    the solver, putative matches, matched boxes, median triangulation angle (deg)."""
    E = len(edge_index)
    x = np.zeros((E, PAIR_FEATURES), dtype=np.float64)
    if not E:
        return x.astype(np.float32)
    inl, used, nm, nb, tri = (np.asarray(support[:, k], dtype=np.float64) for k in range(5))
    incident: list[list[int]] = [[] for _ in range(n)]
    for k, (a, b) in enumerate(edge_index.tolist()):
        incident[a].append(k)
        incident[b].append(k)
    _, cycles = _cycle_errors(n, edge_index, R_rel, inl, incident)
    none = float(_lg(180.0, 3.0))
    x[:, 0] = _lg(inl, 5.0)
    x[:, 1] = inl / np.maximum(used, 1.0)
    x[:, 2] = _lg(nm, 6.0)
    x[:, 3] = _lg(nb, 3.0)
    x[:, 4] = _lg(tri, 3.0)
    x[:, 5] = np.log((inl + 1.0) / (inl.max() + 1.0))  # against the run's strongest pair (<= 0)
    for k, cyc in enumerate(cycles):
        x[k, 6] = float(_lg(min(cyc), 3.0)) if cyc else none
        ok = sum(1 for c in cyc if c < CONSISTENT_DEG)
        x[k, 7] = float(_lg(ok, 3.0))
        x[k, 8] = float(_lg(len(cyc), 3.0))
        x[k, 9] = ok / len(cyc) if cyc else 0.0
        x[k, 10] = float(bool(cyc))
    return x.astype(np.float32)


@dataclass
class ReliabilityParams:
    """The exported ensemble, as numpy arrays: feature scaling ``mean`` and ``std`` (F,); per member ``m<k>.``:
    ``w0`` (F, H), ``b0`` (H,), ``w1`` (H, H), ``b1`` (H,), ``w2`` (H,), ``b2`` (). ``p = sigmoid(mean member logit)``."""

    arrays: dict[str, np.ndarray]

    @property
    def members(self) -> list[str]:
        return sorted({k.split(".")[0] + "." for k in self.arrays if k.startswith("m") and "." in k})


def load_params(path: Path) -> ReliabilityParams:
    with np.load(Path(path)) as z:
        return ReliabilityParams({k: z[k] for k in z.files})


def predict(params: ReliabilityParams, x: np.ndarray) -> np.ndarray:
    """(E, PAIR_FEATURES) features -> (E,) P(rotation error under 5 deg), float64."""
    a = params.arrays
    z = (np.asarray(x, dtype=np.float64) - a["mean"]) / a["std"]
    out = np.zeros(len(z))
    for p in params.members:
        h = np.maximum(z @ a[p + "w0"] + a[p + "b0"], 0.0)
        h = np.maximum(h @ a[p + "w1"] + a[p + "b1"], 0.0)
        out += h @ a[p + "w2"] + a[p + "b2"]
    out /= max(len(params.members), 1)
    return 1.0 / (1.0 + np.exp(-out))


def drop_unreliable(pairs: dict[tuple[int, int], PairGeometry], keys: list[tuple[int, int]], prob: np.ndarray,
                    threshold: float, bridge_threshold: float) -> tuple[dict[tuple[int, int], PairGeometry], list[tuple[int, int]]]:
    """``pairs`` with the unreliable bridges marked :data:`UNRELIABLE`, and those pairs.

    The parts: what the verified pairs (status ``ok``) the model gives at least ``threshold`` hold together. A
    bridge: a judged pair between two parts. Bridges under ``bridge_threshold`` are dropped, so a part that only
    such pairs join to the rest becomes a model of its own (or is left out) instead of being placed by a wrong
    pair. Pairs inside a part are never dropped: the robust averaging already down-weights the wrong ones there,
    and dropping them too moved 9 of the 20 TUM dev subsets by up to 0.13 deg, mostly for the worse."""
    from prago_cli.stages.view_graph import UnionFind

    if not keys:
        return dict(pairs), []
    uf = UnionFind(1 + max(max(p) for p in pairs))
    for p, v in zip(keys, prob):
        if v >= threshold and pairs[p].status == "ok":
            uf.union(*p)
    low = [p for p, v in zip(keys, prob) if v < bridge_threshold and uf.find(p[0]) != uf.find(p[1])]
    out = dict(pairs)
    for p in low:
        out[p] = dataclasses.replace(pairs[p], status=UNRELIABLE)
    return out, low


def judge_pairs(n: int, pairs: dict[tuple[int, int], PairGeometry], params: ReliabilityParams, threshold: float,
                bridge_threshold: float, weight_floor: float = 0.01) -> tuple[dict[tuple[int, int], PairGeometry], dict]:
    """The stage: every judged pair gets ``reliability`` = its probability, at least ``weight_floor`` (the rotation
    averaging's weight is the inlier count times it); the bridges under ``bridge_threshold`` are marked
    :data:`UNRELIABLE` (:func:`drop_unreliable`). Returns the pairs and a report (pairs judged, the dropped pairs
    with their probabilities). When no verified pair (status ``ok``) would be left, nothing is dropped
    (``kept_all`` says why)."""
    keys, x = pair_features(n, pairs)
    prob = predict(params, x) if keys else np.zeros(0)
    weighted = dict(pairs)
    for p, v in zip(keys, prob.tolist()):
        weighted[p] = dataclasses.replace(pairs[p], reliability=1.0 if v >= threshold else max(v, weight_floor))
    out, dropped = drop_unreliable(weighted, keys, prob, threshold, bridge_threshold)
    report: dict = {"num_judged": len(keys), "threshold": threshold, "bridge_threshold": bridge_threshold, "weight_floor": weight_floor,
                    "num_under_threshold": int(np.sum(prob < threshold))}
    if dropped and not any(g.status == "ok" for g in out.values()):
        report.update(num_dropped=0, dropped=[], kept_all="no verified pair would be left")
        return weighted, report
    p_of = dict(zip(keys, prob.tolist()))
    report.update(num_dropped=len(dropped), dropped=[(i, j, round(p_of[(i, j)], 4)) for i, j in dropped])
    return out, report


def choose_alternatives(n: int, pairs: dict[tuple[int, int], PairGeometry], params: ReliabilityParams,
                        alternatives: dict[tuple[int, int], list[tuple[str, PairGeometry]]], margin: float = 0.0
                        ) -> tuple[dict[tuple[int, int], PairGeometry], dict]:
    """The network choosing among a pair's poses (issue #17 item 2): each pair of ``alternatives`` (its candidates
    from :func:`prago_cli.stages.two_view.alternative_poses`) is judged with each candidate in its place, the rest of
    the graph as it is; the candidate with the highest probability replaces the pair's pose where that probability
    beats the pair's own by more than ``margin``. Decisions are taken against the given graph, independently per
    pair. Returns the pairs and a report (per changed pair: kind, probabilities before and after)."""
    keys, x = pair_features(n, pairs)
    base = dict(zip(keys, predict(params, x).tolist())) if keys else {}
    out = dict(pairs)
    changed = []
    for p in sorted(alternatives):
        if p not in base:
            continue
        best, best_p = None, base[p] + margin
        for kind, g in alternatives[p]:
            trial = dict(pairs)
            trial[p] = g
            k2, x2 = pair_features(n, trial)
            if p not in k2:
                continue
            v = float(predict(params, x2[k2.index(p)][None])[0])
            if v > best_p:
                best, best_p = (kind, g), v
        if best is not None:
            out[p] = best[1]
            changed.append({"pair": list(p), "kind": best[0], "before": round(base[p], 4), "after": round(best_p, 4)})
    return out, {"num_judged": len(alternatives), "changed": changed}
