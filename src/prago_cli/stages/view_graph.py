"""Stage 4: the view graph: which estimated pairs become edges, and its connected components.

A pair is a *candidate* when its boxes match (at least ``min_box_matches``) and its 5-point estimate
has at least ``TwoViewConfig.min_inliers`` cheirality inliers (``PairGeometry.status == "ok"``).
Weakly supported pairs are often wrong by tens of degrees (repeated structure, short baselines), so
the graph is built in two tiers: every candidate with at least ``strong_min_inliers`` inliers, then,
strongest first, the weaker candidates that join two components of the graph so far (as Kruskal's
algorithm would): they attach cameras that no strong edge reaches without letting weak edges vote
where strong ones already decide. ``strong_min_inliers = 0`` keeps every candidate. A last tier
attaches what is still apart through pairs with only a handful of inliers (the paper keeps every
pair with 3 matched boxes; these poses are rough, and are reported as such).

Entry point: :func:`build_view_graph`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prago_cli.types import PairGeometry


@dataclass(frozen=True)
class ViewGraphConfig:
    strong_min_inliers: int = 30  # candidates with this many inliers are always edges
    bridge_weak_edges: bool = True  # weaker candidates join components (strongest first)
    attach_min_inliers: int = 6  # last tier: pairs with this many 5-point inliers attach what is still apart (0: off)
    min_component_size: int = 2  # smaller components are not reconstructed


@dataclass
class ViewGraph:
    """Selected edges and the components to reconstruct (largest first)."""

    edges: list[tuple[int, int]]
    components: list[list[int]]  # image indices, sorted, largest component first
    weak_edges: list[tuple[int, int]] = field(default_factory=list)  # bridging edges below the strong tier
    attach_edges: list[tuple[int, int]] = field(default_factory=list)  # last-tier edges (below min_inliers)
    left_out: dict[int, str] = field(default_factory=dict)  # image index -> reason


class UnionFind:
    """Disjoint sets over ``0..n-1`` that grow one union at a time (Kruskal-style tiers, spanning trees);
    for the components of a fixed edge list use :func:`connected_components`."""

    def __init__(self, n: int):
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> bool:
        """Join the sets of ``a`` and ``b``; False when they were one already."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[max(ra, rb)] = min(ra, rb)
        return True


def connected_components(n: int, edges) -> list[list[int]]:
    """Components of the graph on ``0..n-1`` (scipy's ``csgraph``), each sorted, largest first (ties: the
    smallest first member first).

    ``bench/bench_vs_pycolmap.py``, rows "3 connected components": the same partitions as a union-find;
    csgraph is 2.4x faster on 20,000-node graphs, the union-find 20x faster (30 against 590 microseconds)
    on view-graph-sized ones, where neither matters."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as _cc

    e = np.asarray(list(edges), dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = _cc(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for k, label in enumerate(labels.tolist()):
        groups.setdefault(label, []).append(k)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def components_of(nodes: list[int], edges) -> list[list[int]]:
    """:func:`connected_components` of the subgraph on ``nodes`` (global indices in, global indices out)."""
    local = {g: k for k, g in enumerate(nodes)}
    return [[nodes[k] for k in c] for c in connected_components(len(nodes), [(local[a], local[b]) for a, b in edges])]


def _is_strong(g: PairGeometry, cfg: ViewGraphConfig) -> bool:
    """A pair of the first tier: a candidate with at least ``strong_min_inliers`` inliers."""
    return g.status == "ok" and g.num_inliers >= cfg.strong_min_inliers


def build_view_graph(
    n: int, pairs: dict[tuple[int, int], PairGeometry], cfg: ViewGraphConfig = ViewGraphConfig(),
    active: list[int] | None = None,
) -> ViewGraph:
    """Select edges and split into components; ``active`` lists the images that took part (default all).

    Tiers: (1) candidates with ``strong_min_inliers``; (2) weaker candidates that join components,
    strongest first; (3) pairs that passed box matching but have fewer than ``TwoViewConfig.min_inliers``
    (and at least ``attach_min_inliers``) 5-point inliers: *all* such pairs between components that
    are still apart join the graph, so that rotation averaging's hypothesis scoring, not the inlier
    count alone, picks between them. Images reached only through tier 3 are registered with a rough
    pose; ``attach_edges`` lists those edges so the caller can report them.
    """
    active_set = set(range(n)) if active is None else set(active)
    usable = [g for g in pairs.values() if g.i in active_set and g.j in active_set]
    cands = [g for g in usable if g.status == "ok"]
    strong = [g for g in cands if _is_strong(g, cfg)]
    weak = sorted((g for g in cands if g.num_inliers < cfg.strong_min_inliers), key=lambda g: (-g.num_inliers, g.i, g.j))
    edges = [g.pair for g in sorted(strong, key=lambda g: g.pair)]
    uf = UnionFind(n)
    for i, j in edges:
        uf.union(i, j)
    weak_edges: list[tuple[int, int]] = []
    if cfg.bridge_weak_edges:
        for g in weak:
            if uf.union(g.i, g.j):
                weak_edges.append(g.pair)
    attach_edges: list[tuple[int, int]] = []
    if cfg.attach_min_inliers > 0:
        rough = [g for g in usable if g.status == "few_inliers" and g.num_inliers >= cfg.attach_min_inliers]
        # decide every component pair on the state before this tier, so each gets all its links
        roots = {k: uf.find(k) for k in range(n)}
        for g in sorted(rough, key=lambda g: (-g.num_inliers, g.i, g.j)):
            if roots[g.i] != roots[g.j]:
                attach_edges.append(g.pair)
                uf.union(g.i, g.j)
    edges = sorted(edges + weak_edges + attach_edges)
    all_comps = [c for c in connected_components(n, edges) if set(c) <= active_set]
    comps = [c for c in all_comps if len(c) >= cfg.min_component_size]
    in_model = {k for c in comps for k in c}
    left_out: dict[int, str] = {}
    for k in sorted(active_set - in_model):
        mine = [g for g in pairs.values() if k in (g.i, g.j)]
        best_boxes = max((len(g.box_matches) for g in mine), default=0)
        best_inl = max((g.num_inliers for g in mine), default=0)
        size = next((len(c) for c in all_comps if k in c), 1)
        if size > 1:
            left_out[k] = f"in a component of {size} images, below the minimum of {cfg.min_component_size}"
        elif not mine or best_boxes == 0:
            left_out[k] = "no box matched with any other image"
        elif all(g.status == "few_boxes" for g in mine):
            left_out[k] = f"too few matched boxes with every other image (best: {best_boxes})"
        elif any(g.status == "unreliable" for g in mine):  # stages.edge_reliability.UNRELIABLE
            n_unrel = sum(1 for g in mine if g.status == "unreliable")
            left_out[k] = (f"its pairs that could hold it were judged unreliable ({n_unrel} by the edge-reliability network; "
                           f"best inliers {best_inl}; --set networks.edges=off keeps them)")
        else:
            left_out[k] = f"no pair with enough 5-point inliers (best: {best_inl})"
    return ViewGraph(edges=edges, components=comps, weak_edges=weak_edges, attach_edges=attach_edges, left_out=left_out)


def pairs_between_parts(
    n: int, pairs: dict[tuple[int, int], PairGeometry], cfg: ViewGraphConfig = ViewGraphConfig(),
    active: list[int] | None = None, bridge_min_inliers: int = 0,
) -> list[tuple[int, int]]:
    """The pairs whose images the strong tier of :func:`build_view_graph` leaves in different parts
    (empty when it holds every ``active`` image together), in pair order: the pairs that weak and attach
    edges would otherwise decide on a handful of inliers. Only pairs of ``pairs`` (those matched) are returned.

    A strong edge with fewer than ``bridge_min_inliers`` inliers that is the only link between two parts
    (a bridge: no cycle checks it) does not hold them together here: such single links are where a wrong
    pose with 30-60 inliers decides how two parts sit (TUM subset g017, seed 1: one 32-inlier pair 10
    degrees off)."""
    active = list(range(n)) if active is None else sorted(active)
    act = set(active)
    strong = [p for p, g in pairs.items() if _is_strong(g, cfg) and g.i in act and g.j in act]
    if bridge_min_inliers > 0:
        n_parts = len(connected_components(n, strong))
        # removing a bridge leaves the others bridges (it lies on no cycle): test each against all strong
        weak_bridges = {e for e in strong if pairs[e].num_inliers < bridge_min_inliers
                        and len(connected_components(n, [f for f in strong if f != e])) > n_parts}
        strong = [e for e in strong if e not in weak_bridges]
    part = {k: c for c, comp in enumerate(connected_components(n, strong)) for k in comp}
    # only the pairs that were matched (all of them under exhaustive pairs; a pair selection leaves others out)
    return [(i, j) for a, i in enumerate(active) for j in active[a + 1:] if part[i] != part[j] and (i, j) in pairs]


def edge_arrays(
    component: list[int], edges: list[tuple[int, int]], pairs: dict[tuple[int, int], PairGeometry]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edges of one component in local indices: (E, 2) index pairs, (E, 3, 3) R, (E, 3) t, (E,) inlier counts."""
    local = {g: k for k, g in enumerate(component)}
    sel = [e for e in edges if e[0] in local and e[1] in local]
    idx = np.array([(local[i], local[j]) for i, j in sel], dtype=np.int64).reshape(-1, 2)
    R = np.array([pairs[e].cam2_from_cam1.R for e in sel]).reshape(-1, 3, 3)
    t = np.array([pairs[e].cam2_from_cam1.t for e in sel]).reshape(-1, 3)
    # the inlier count, times the edge-reliability network's probability where it judged the pair
    w = np.array([pairs[e].num_inliers * (1.0 if pairs[e].reliability is None else pairs[e].reliability) for e in sel], dtype=np.float64)
    return idx, R, t, w
