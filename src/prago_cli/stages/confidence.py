"""Stage 7: a per-camera confidence: the probability that a registered image's rotation error is under 5 deg.

Inputs (:func:`confidence_inputs`), all observable at run time, per component after the averaging:

* per pair that the rotation averaging used (an undirected edge): its support (5-point inliers, inlier
  ratio, matched boxes, median triangulation angle), its tier in the view graph, its residual against the
  averaged rotations, and its direction's residual against BATA's centres;
* per camera: aggregates of its edges (degree, inlier mass, the strongest and second-strongest edge, how
  much of its support the averaged rotations agree with), the rotation cycles (triangles) through it, and
  whether it lies outside the largest part that strong pairs hold together or is weakly constrained;
* per camera, the stability of its rotation under other starts of the averaging: ``SPREAD_STARTS`` spanning trees
  of the component's pairs, each followed by the robust IRLS (:mod:`prago_cli.stages.rotation_averaging`'s own
  functions, its default config), and the share of those solutions that place the camera as the averaged
  rotations do (:func:`start_agreement`).

The model (:class:`ConfidenceParams`, :func:`predict`) is a small message-passing network over the view
graph: an input layer, ``R`` rounds of messages along the edges (mean over neighbours), a logistic output.
It is trained by ``prago train-confidence`` (:mod:`prago_cli.lab.confidence_train`) on real graphs, exported
both as TorchScript (golden reference) and as numpy arrays (``confidence.npz``), and evaluated here in numpy:
no torch import, well under a millisecond on 8 images.

Entry points: :func:`confidence_inputs`, :func:`predict`, :func:`load_params`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

CONFIDENCE_WARN_BELOW = 0.5  # the run summary warns about registered images under this confidence
CONSISTENT_DEG = 3.0  # an edge (or a rotation cycle) within this many degrees agrees with the averaged rotations
MAX_TRIANGLE_NEIGHBOURS = 16  # cycles through a camera: among its strongest edges only (bounded cost on large graphs)
NODE_FEATURES = 29
SPREAD_STARTS = 12  # averaging starts behind start_agreement (the run's own averaging tries 32; 12 keep the stage cheap)
SPREAD_STARTS_LARGE = 4  # ... on components of more than SPREAD_LARGE_ABOVE cameras, where each start costs
SPREAD_LARGE_ABOVE = 64  # a second or so (dino, 300 cameras: 4.5 s for 12 starts); beyond the training graphs' 30 anyway
SPREAD_AGREE_DEG = 5.0  # a start's solution places a camera as the averaged rotations do within this many degrees
SPREAD_CLOSE_SCORE = 0.8  # alternatives whose consensus score is at least this share of the best one's
EDGE_FEATURES = 13
SUPPORT_COLUMNS = 5
WEIGHTS_FILE = "confidence.npz"


@dataclass
class ConfidenceInputs:
    """One component's inputs. Shapes: ``node_x`` (n, NODE_FEATURES) float32; ``edge_index`` (E, 2) int64
    local camera indices, ``i < j``; ``edge_x`` (E, EDGE_FEATURES) float32."""

    node_x: np.ndarray
    edge_index: np.ndarray
    edge_x: np.ndarray


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles of (..., 3, 3) matrices, degrees."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _lg(x, scale: float) -> np.ndarray:
    return np.log1p(np.maximum(np.asarray(x, dtype=np.float64), 0.0)) / scale


def confidence_inputs(
    n: int,
    edge_index: np.ndarray,
    R_rel: np.ndarray,
    support: np.ndarray,
    tier: np.ndarray,
    R_abs: np.ndarray,
    centres: np.ndarray | None,
    direction_edges: np.ndarray | None,
    directions: np.ndarray | None,
    outside_main_part: np.ndarray,
    weakly_constrained: np.ndarray,
) -> ConfidenceInputs:
    """The confidence network's inputs for one component.

    Args:
        n: cameras in the component.
        edge_index: (E, 2) local indices ``i < j`` of the pairs the rotation averaging used.
        R_rel: (E, 3, 3) their ``cam2_from_cam1`` rotations (1 = i, 2 = j).
        support: (E, SUPPORT_COLUMNS) per pair: 5-point inliers, putative matches, matched boxes, median
            triangulation angle (deg), 1 where the pose is the affine pass's (asift matches) else 0.
        tier: (E,) 0 = verified pair not selected as an edge, 1 = view-graph edge, 2 = attach-tier edge.
        R_abs: (n, 3, 3) averaged ``cam_from_world`` rotations.
        centres: (n, 3) camera centres from translation averaging, or None.
        direction_edges: (D, 2) local pairs whose directions placed the centres, ``directions`` (D, 3) the unit
            world directions of ``c_i - c_j``; None when there are none.
        outside_main_part: (n,) bool, weakly_constrained: (n,) bool.

    Edge inputs: support (inliers, ratio, boxes, triangulation angle, from the affine pass), tier, residual against the
    averaged rotations, BATA's direction residual, and the rotation triangles through the edge (smallest cycle
    error, how many agree). Node inputs: aggregates of the camera's edges (degree, inlier mass, strongest and
    second-strongest, smallest and second-smallest residual, consistent edges and their mass, the strongest
    consistent edge, the share of its edges from the affine pass), the triangles through it, its part and constraint, the
    component's own statistics (size, median residual, share of consistent edges, median inliers, share outside
    the main part, median direction residual), and its stability under other averaging starts
    (:func:`start_agreement`: the share of starts that agree on it, its largest disagreement under a
    well-scoring alternative, the distinct solutions and the distinct starts)."""
    edge_index = np.asarray(edge_index, dtype=np.int64).reshape(-1, 2)
    E = len(edge_index)
    sup = np.asarray(support, dtype=np.float64).reshape(E, SUPPORT_COLUMNS)
    inl, nm, nb, tri, aff = sup[:, 0], sup[:, 1], sup[:, 2], sup[:, 3], sup[:, 4]
    ii, jj = edge_index[:, 0], edge_index[:, 1]
    R_rel = np.asarray(R_rel, dtype=np.float64).reshape(E, 3, 3)
    if E:
        # residual of cam_j_from_cam_i against R_j R_i^T
        res = _angle_deg(np.einsum("eba,ebc->eac", R_rel, R_abs[jj] @ np.transpose(R_abs[ii], (0, 2, 1))))
    else:
        res = np.zeros(0)
    tres = np.full(E, np.nan)
    if centres is not None and direction_edges is not None and len(direction_edges):
        lookup = {(int(a), int(b)): k for k, (a, b) in enumerate(edge_index)}
        d = centres[direction_edges[:, 0]] - centres[direction_edges[:, 1]]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        ang = np.degrees(np.arccos(np.clip(np.sum(d * directions, axis=1), -1.0, 1.0)))
        for (a, b), v in zip(direction_edges.tolist(), ang.tolist()):
            k = lookup.get((min(a, b), max(a, b)))
            if k is not None:
                tres[k] = v
    has_t = ~np.isnan(tres)
    incident: list[list[int]] = [[] for _ in range(n)]
    for k, (a, b) in enumerate(edge_index.tolist()):
        incident[a].append(k)
        incident[b].append(k)
    cycles, edge_cycles = _cycle_errors(n, edge_index, R_rel, inl, incident)
    none = _lg(180.0, 3.0)
    edge_x = np.zeros((E, EDGE_FEATURES))
    if E:
        edge_x[:, :9] = np.stack([
            _lg(inl, 5.0), inl / np.maximum(nm, 1.0), _lg(nb, 3.0), _lg(res, 3.0), _lg(tri, 3.0),
            (tier == 1).astype(float), (tier == 2).astype(float), np.where(has_t, _lg(np.nan_to_num(tres), 3.0), 0.0), has_t.astype(float),
        ], axis=1)
        for k, cyc in enumerate(edge_cycles):
            edge_x[k, 9] = _lg(min(cyc), 3.0) if cyc else none
            edge_x[k, 10] = _lg(sum(1 for x in cyc if x < CONSISTENT_DEG), 3.0)
            edge_x[k, 11] = float(bool(cyc))
        edge_x[:, 12] = aff

    consistent = res < CONSISTENT_DEG
    g_med = float(np.median(res)) if E else 0.0
    g_frac = float(np.mean(consistent)) if E else 0.0
    g_inl = _lg(np.median(inl), 6.0) if E else 0.0
    g_out = float(np.mean(outside_main_part)) if n else 0.0
    g_tres = float(np.median(edge_x[has_t, 7])) if has_t.any() else 0.0
    node_x = np.zeros((n, NODE_FEATURES))
    for c in range(n):
        ks = np.array(incident[c], dtype=np.int64)
        f = node_x[c]
        f[11], f[12], f[13] = n / 30.0, _lg(g_med, 3.0), g_frac
        f[9], f[10] = float(outside_main_part[c]), float(weakly_constrained[c])
        f[20], f[21], f[22] = g_inl, g_out, g_tres
        if len(ks) == 0:
            f[4] = f[5] = f[14] = f[23] = none
            continue
        w = inl[ks]
        top = np.sort(w)[::-1]
        f[0], f[1], f[2] = _lg(len(ks), 3.0), _lg(w.sum(), 7.0), _lg(top[0], 6.0)
        f[3] = _lg(top[1] if len(top) > 1 else 0.0, 6.0)
        r = res[ks]
        f[4] = _lg(r.min(), 3.0)
        o = np.argsort(r)
        cw = np.cumsum(w[o])
        f[5] = _lg(r[o][np.searchsorted(cw, 0.5 * cw[-1])] if cw[-1] > 0 else np.median(r), 3.0)
        cons = consistent[ks]
        f[6] = _lg(cons.sum(), 3.0)
        f[7] = float(w[cons].sum() / w.sum()) if w.sum() > 0 else 0.0
        f[8] = _lg(w[cons].sum(), 7.0)
        cyc = cycles[c]
        f[14] = _lg(min(cyc) if cyc else 180.0, 3.0)
        f[15] = float(bool(cyc))
        f[16] = _lg(sum(1 for x in cyc if x < CONSISTENT_DEG), 3.0)
        t = tres[ks][has_t[ks]]
        f[17] = _lg(np.median(t), 3.0) if len(t) else none
        f[18] = float(np.mean([x < CONSISTENT_DEG for x in cyc])) if cyc else 0.0
        f[19] = _lg(w[cons].max() if cons.any() else 0.0, 6.0)
        f[23] = _lg(np.sort(r)[1], 3.0) if len(r) > 1 else none
        f[24] = float(np.mean(aff[ks]))
    node_x[:, 25:29] = start_agreement(n, edge_index, R_rel, inl, R_abs)
    return ConfidenceInputs(node_x.astype(np.float32), edge_index, edge_x.astype(np.float32))


def _pairwise_disagreement(R_abs: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(n,) per camera i: the median over the other cameras j of the angle (deg) between the relative rotations
    ``R_i R_j^T`` of ``R_abs`` and of ``S`` (both (n, 3, 3) ``cam_from_world``; free of the gauge).

    With ``G_i = R_i^T S_i`` the angle of ``(R_i R_j^T)^T S_i S_j^T`` is that of ``G_j G_i^T``, whose trace is the
    elementwise product of ``G_i`` and ``G_j``."""
    n = len(R_abs)
    G = (np.swapaxes(R_abs, -1, -2) @ S).reshape(n, 9)
    ang = np.degrees(np.arccos(np.clip((G @ G.T - 1.0) / 2.0, -1.0, 1.0)))
    ang[np.arange(n), np.arange(n)] = np.nan
    return np.nanmedian(ang, axis=1)


def start_agreement(n: int, edge_index: np.ndarray, R_rel: np.ndarray, inliers: np.ndarray, R_abs: np.ndarray) -> np.ndarray:
    """(n, 4) node inputs: how stable each camera's averaged rotation is under other starts of the averaging.

    ``SPREAD_STARTS`` spanning trees of the component's pairs (``SPREAD_STARTS_LARGE`` above ``SPREAD_LARGE_ABOVE``
    cameras; inlier weights, seed 0: the maximum tree, then
    randomly perturbed ones), each followed by the robust IRLS of the rotation averaging stage with its default
    config (:func:`~prago_cli.stages.rotation_averaging.spanning_tree_starts`, the starts of
    :func:`~prago_cli.stages.rotation_averaging.average_rotations`), give one solution per start. Columns: the share of starts whose solution places the camera within
    ``SPREAD_AGREE_DEG`` of ``R_abs`` (:func:`_pairwise_disagreement`); the largest such disagreement among the
    starts whose consensus score is at least ``SPREAD_CLOSE_SCORE`` of the best (log-scaled); the distinct
    solutions and the distinct starts (log-scaled). Components of one or two cameras, or whose pairs do not
    connect them: agreement 1, no disagreement, one solution, one start."""
    from prago_cli.stages import rotation_averaging as ra

    out = np.zeros((n, 4))
    out[:, 0] = 1.0
    out[:, 2] = out[:, 3] = _lg(1.0, 3.0)
    edge_index = np.asarray(edge_index, dtype=np.int64).reshape(-1, 2)
    if n < 3 or len(edge_index) < n - 1:
        return out
    w = np.maximum(np.asarray(inliers, dtype=np.float64), 1.0)
    if len(ra.spanning_tree_hypotheses(n, edge_index, w, 1)[0]) != n - 1:  # the pairs do not connect the component
        return out
    num = SPREAD_STARTS if n <= SPREAD_LARGE_ABOVE else SPREAD_STARTS_LARGE
    _, starts = ra.spanning_tree_starts(n, edge_index, R_rel, w, ra.RotationAveragingConfig(), num, 0)
    dis_a = np.array([_pairwise_disagreement(R_abs, S) for S in starts])
    cons_a = np.array([ra.consensus_score(S, edge_index, R_rel, w) for S in starts])
    close = cons_a >= SPREAD_CLOSE_SCORE * cons_a.max()
    out[:, 0] = np.mean(dis_a < SPREAD_AGREE_DEG, axis=0)
    out[:, 1] = _lg(np.max(np.where(close[:, None], dis_a, 0.0), axis=0), 3.0)
    out[:, 2] = _lg(len(ra.distinct_solutions(starts)), 3.0)
    out[:, 3] = _lg(len(starts), 3.0)
    return out


def _cycle_errors(n: int, edge_index: np.ndarray, R_rel: np.ndarray, inl: np.ndarray,
                  incident: list[list[int]]) -> tuple[list[list[float]], list[list[float]]]:
    """The rotation errors (deg) of the triangles through each camera, among its strongest
    ``MAX_TRIANGLE_NEIGHBOURS`` edges, and of the triangles through each edge (each triangle counted once per edge)."""
    rel: dict[tuple[int, int], tuple[int, np.ndarray]] = {}
    for k, (a, b) in enumerate(edge_index.tolist()):
        rel[(a, b)] = (k, R_rel[k])  # cam_b_from_cam_a
        rel[(b, a)] = (k, R_rel[k].T)
    out: list[list[float]] = [[] for _ in range(n)]
    per_edge: list[list[float]] = [[] for _ in range(len(edge_index))]
    seen: set[tuple[int, int, int]] = set()
    for c in range(n):
        ks = sorted(incident[c], key=lambda k: -inl[k])[:MAX_TRIANGLE_NEIGHBOURS]
        nbrs = [int(edge_index[k, 1] if edge_index[k, 0] == c else edge_index[k, 0]) for k in ks]
        for x in range(len(nbrs)):
            for y in range(x + 1, len(nbrs)):
                a, b = nbrs[x], nbrs[y]
                if (a, b) in rel:  # c -> a -> b -> c
                    err = float(_angle_deg(rel[(b, c)][1] @ rel[(a, b)][1] @ rel[(c, a)][1]))
                    out[c].append(err)
                    tri = tuple(sorted((a, b, c)))
                    if tri not in seen:
                        seen.add(tri)
                        for e in ((c, a), (a, b), (b, c)):
                            per_edge[rel[e][0]].append(err)
    return out, per_edge


# --------------------------------------------------------------------------------------------- the model


@dataclass
class ConfidenceParams:
    """The exported network, as numpy arrays (names as in the TorchScript module's ``state_dict``).

    Feature scaling ``mean_x``, ``std_x`` (F,), ``mean_e``, ``std_e`` (G,), shared by the members; per member
    (prefix ``m<k>.`` in an ensemble of several, none for a single network): ``w_in`` (F, H), ``b_in`` (H,); per
    round r: ``w_msg.<r>`` (H + G, H), ``b_msg.<r>`` (H,), ``w_upd.<r>`` (2H, H), ``b_upd.<r>`` (H,); ``w_out`` (H,),
    ``b_out`` (). Optional linear member ``lin_w``, ``lin_mean``, ``lin_std`` (F,), ``lin_b``, ``blend`` (): the logit
    becomes ``blend * mean member logit + (1 - blend) * (((node_x - lin_mean) / lin_std) @ lin_w + lin_b)``.
    Optional calibration ``cal_a``, ``cal_b`` (): ``p = sigmoid(cal_a * logit + cal_b)``. Optional input ranges ``lo_x``,
    ``hi_x`` (F,), ``lo_e``, ``hi_e`` (G,): the training inputs' per-feature extremes, to which the inputs are clamped
    first (trained on 8-image graphs, the model would extrapolate a 30-image component's size and degrees)."""

    arrays: dict[str, np.ndarray]

    @property
    def members(self) -> list[str]:
        """The members' key prefixes (``[""]`` for a single network)."""
        if "w_in" in self.arrays:
            return [""]
        return sorted({k.split(".", 1)[0] + "." for k in self.arrays if k.endswith(".w_in")}, key=lambda p: int(p[1:-1]))

    def rounds(self, prefix: str = "") -> int:
        return sum(1 for k in self.arrays if k.startswith(prefix + "w_msg."))


def load_params(path: Path) -> ConfidenceParams:
    """The weights of ``path``; a ValueError if they were trained on another set of inputs than this code computes."""
    with np.load(path, allow_pickle=False) as z:
        params = ConfidenceParams({k: np.asarray(z[k], dtype=np.float64) for k in z.files})
    widths = (params.arrays["mean_x"].shape, params.arrays["mean_e"].shape)
    if widths != ((NODE_FEATURES,), (EDGE_FEATURES,)):
        raise ValueError(f"{path}: weights for {widths[0][0]} node and {widths[1][0]} edge inputs, this code computes "
                         f"{NODE_FEATURES} and {EDGE_FEATURES} (retrain with prago train-confidence)")
    return params


def predict(params: ConfidenceParams, inputs: ConfidenceInputs) -> np.ndarray:
    """(n,) probabilities that each camera's rotation error is under 5 deg (numpy float64 forward pass of
    :class:`prago_cli.lab.confidence_train.ConfidenceEnsemble`; golden-tested against its TorchScript export)."""
    a = params.arrays
    node_x, edge_x = inputs.node_x.astype(np.float64), inputs.edge_x.astype(np.float64)
    if "lo_x" in a:  # inputs outside the training range are clamped to it (ConfidenceParams)
        node_x = np.clip(node_x, a["lo_x"], a["hi_x"])
        edge_x = np.clip(edge_x, a["lo_e"], a["hi_e"])
    x = (node_x - a["mean_x"]) / a["std_x"]
    n = len(x)
    e = (edge_x - a["mean_e"]) / a["std_e"]
    src = np.r_[inputs.edge_index[:, 0], inputs.edge_index[:, 1]].astype(np.int64)
    dst = np.r_[inputs.edge_index[:, 1], inputs.edge_index[:, 0]].astype(np.int64)
    ee = np.concatenate([e, e], axis=0)
    deg = np.maximum(np.bincount(dst, minlength=n), 1).astype(np.float64)[:, None]
    logits = []
    for p in params.members:
        h = np.maximum(x @ a[p + "w_in"] + a[p + "b_in"], 0.0)
        for r in range(params.rounds(p)):
            m = np.maximum(np.concatenate([h[src], ee], axis=1) @ a[f"{p}w_msg.{r}"] + a[f"{p}b_msg.{r}"], 0.0)
            agg = np.zeros_like(h)
            np.add.at(agg, dst, m)
            h = np.maximum(np.concatenate([h, agg / deg], axis=1) @ a[f"{p}w_upd.{r}"] + a[f"{p}b_upd.{r}"], 0.0)
        logits.append(h @ a[p + "w_out"] + a[p + "b_out"])
    logit = np.mean(logits, axis=0)
    if "blend" in a:  # the linear member
        lin = ((node_x - a["lin_mean"]) / a["lin_std"]) @ a["lin_w"] + a["lin_b"]
        logit = a["blend"] * logit + (1.0 - a["blend"]) * lin
    if "cal_a" in a:
        logit = a["cal_a"] * logit + a["cal_b"]
    return 1.0 / (1.0 + np.exp(-logit))
