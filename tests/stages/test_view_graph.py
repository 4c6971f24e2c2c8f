"""Tests of prago_cli.stages.view_graph: edge tiers, bridging, components and left-out reasons."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import random_rotation
from prago_cli.types import BoxMatches, PairGeometry
from prago_cli.stages.view_graph import ViewGraphConfig, build_view_graph, edge_arrays


def _pair(i: int, j: int, inliers: int, status: str = "ok", boxes: int = 3, rel: Rigid3 | None = None) -> PairGeometry:
    bm = BoxMatches(np.stack([np.arange(boxes), np.arange(boxes)], 1).astype(np.int64), np.full(boxes, 5, np.int64))
    g = PairGeometry(i=i, j=j, num_matches=inliers + 10, box_matches=bm, status=status)
    g.num_inliers = inliers
    g.cam2_from_cam1 = rel if rel is not None else Rigid3(np.eye(3), np.array([1.0, 0, 0]))
    return g


def _pairs(*gs: PairGeometry) -> dict[tuple[int, int], PairGeometry]:
    return {g.pair: g for g in gs}


def test_strong_edges_and_bridging_picks_the_strongest_weak_edge():
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 40), _pair(2, 3, 20), _pair(0, 3, 25), _pair(1, 3, 10))
    g = build_view_graph(4, pairs, ViewGraphConfig(strong_min_inliers=30))
    assert g.weak_edges == [(0, 3)]
    assert g.edges == [(0, 1), (0, 3), (1, 2)]
    assert g.components == [[0, 1, 2, 3]]
    assert g.left_out == {}


def test_weak_edges_inside_a_component_are_not_added():
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 40), _pair(0, 2, 29))
    g = build_view_graph(3, pairs, ViewGraphConfig(strong_min_inliers=30))
    assert g.edges == [(0, 1), (1, 2)] and g.weak_edges == []


def test_bridging_joins_components_like_kruskal():
    # two strong islands {0,1} and {2,3}, and camera 4 reachable only through weak edges
    pairs = _pairs(
        _pair(0, 1, 80), _pair(2, 3, 80),
        _pair(1, 2, 12), _pair(0, 3, 20),  # the stronger bridge wins, the other would close a cycle
        _pair(3, 4, 16), _pair(2, 4, 15),
    )
    g = build_view_graph(5, pairs, ViewGraphConfig(strong_min_inliers=30))
    assert sorted(g.weak_edges) == [(0, 3), (3, 4)]
    assert g.weak_edges == [(0, 3), (3, 4)]  # strongest first
    assert g.components == [[0, 1, 2, 3, 4]]


def test_no_bridging_leaves_weak_cameras_out():
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 40), _pair(2, 3, 20), _pair(0, 3, 25))
    g = build_view_graph(4, pairs, ViewGraphConfig(strong_min_inliers=30, bridge_weak_edges=False))
    assert g.edges == [(0, 1), (1, 2)] and g.weak_edges == []
    assert g.components == [[0, 1, 2]]
    assert g.left_out == {3: "no pair with enough 5-point inliers (best: 25)"}


def test_strong_min_inliers_zero_keeps_every_candidate():
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 4), _pair(0, 2, 3), _pair(0, 3, 7, status="few_inliers"))
    g = build_view_graph(4, pairs, ViewGraphConfig(strong_min_inliers=0, attach_min_inliers=0))
    assert g.edges == [(0, 1), (0, 2), (1, 2)] and g.weak_edges == []
    assert 3 in g.left_out


def test_components_sorted_largest_first():
    pairs = _pairs(_pair(0, 5, 50), _pair(1, 2, 50), _pair(2, 3, 50), _pair(3, 4, 50), _pair(6, 7, 50))
    g = build_view_graph(8, pairs)
    assert g.components == [[1, 2, 3, 4], [0, 5], [6, 7]]  # equal sizes: by smallest image index
    g = build_view_graph(8, pairs, ViewGraphConfig(min_component_size=3))
    assert g.components == [[1, 2, 3, 4]]
    assert set(g.left_out) == {0, 5, 6, 7}


def test_left_out_reasons():
    pairs = _pairs(
        _pair(0, 1, 50),
        _pair(0, 2, 0, status="few_boxes", boxes=2),
        _pair(1, 2, 0, status="few_boxes", boxes=1),
        _pair(0, 3, 0, status="few_boxes", boxes=0),
        _pair(1, 4, 9, status="few_inliers"),
        _pair(0, 4, 0, status="few_boxes", boxes=1),
        _pair(1, 5, 0, status="ransac_failed"),
    )
    g = build_view_graph(7, pairs, ViewGraphConfig(attach_min_inliers=10))
    assert g.components == [[0, 1]]
    assert g.left_out[2] == "too few matched boxes with every other image (best: 2)"
    assert g.left_out[3] == "no box matched with any other image"
    assert g.left_out[4] == "no pair with enough 5-point inliers (best: 9)"
    assert g.left_out[5] == "no pair with enough 5-point inliers (best: 0)"
    assert g.left_out[6] == "no box matched with any other image"  # in no pair at all
    assert set(g.left_out) == {2, 3, 4, 5, 6}


def test_inactive_images_are_ignored():
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 50), _pair(2, 3, 50))
    g = build_view_graph(4, pairs, active=[0, 1, 3])
    assert g.edges == [(0, 1)]
    assert g.components == [[0, 1]]
    assert set(g.left_out) == {3}  # 2 did not take part: it is not reported here


def test_edge_arrays_local_indices(rng):
    R = random_rotation(rng, 3)
    rels = [Rigid3(R[k], rng.normal(size=3)) for k in range(3)]
    pairs = _pairs(_pair(2, 5, 40, rel=rels[0]), _pair(5, 9, 60, rel=rels[1]), _pair(2, 9, 70, rel=rels[2]), _pair(1, 2, 80))
    idx, Rs, ts, w = edge_arrays([2, 5, 9], [(2, 5), (2, 9), (5, 9), (1, 2)], pairs)
    np.testing.assert_array_equal(idx, [[0, 1], [0, 2], [1, 2]])
    np.testing.assert_allclose(Rs, [R[0], R[2], R[1]])
    np.testing.assert_allclose(ts, [rels[0].t, rels[2].t, rels[1].t])
    np.testing.assert_allclose(w, [40, 70, 60])
    idx, Rs, ts, w = edge_arrays([0, 3], [(1, 2)], pairs)
    assert idx.shape == (0, 2) and Rs.shape == (0, 3, 3) and ts.shape == (0, 3) and w.shape == (0,)


def test_left_out_reason_for_a_too_small_component():
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 50), _pair(3, 4, 80))
    g = build_view_graph(5, pairs, ViewGraphConfig(min_component_size=3))
    assert g.components == [[0, 1, 2]]
    assert set(g.left_out) == {3, 4}
    assert "5-point inliers" not in g.left_out[3]


def test_attach_tier_joins_what_is_still_apart_through_every_rough_pair():
    # {0,1} and {2,3} are solid; no candidate links them; two rough pairs do, one rough pair is inside
    pairs = _pairs(
        _pair(0, 1, 80), _pair(2, 3, 80),
        _pair(1, 2, 8, status="few_inliers"), _pair(0, 3, 7, status="few_inliers"),
        _pair(2, 4, 5, status="few_inliers"),  # below the floor: camera 4 stays out
    )
    g = build_view_graph(5, pairs, ViewGraphConfig(attach_min_inliers=6))
    assert g.attach_edges == [(1, 2), (0, 3)]  # strongest first, both kept for the averaging to judge
    assert g.components == [[0, 1, 2, 3]]
    assert 4 in g.left_out
    off = build_view_graph(5, pairs, ViewGraphConfig(attach_min_inliers=0))
    assert off.attach_edges == [] and off.components == [[0, 1], [2, 3]]


def test_pairs_between_parts_of_the_strong_tier():
    from prago_cli.stages.view_graph import pairs_between_parts

    # strong: 0-1, 1-2 and 3-4; 2-3 weak, 4-5 failed; 6 not active
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 40), _pair(3, 4, 80), _pair(2, 3, 20), _pair(4, 5, 90, status="ransac_failed"))
    got = pairs_between_parts(7, pairs, ViewGraphConfig(strong_min_inliers=30), active=[0, 1, 2, 3, 4, 5])
    assert got == [(2, 3), (4, 5)]  # only pairs that were matched (a pair selection leaves the others out)
    # every pair matched (exhaustive), the same parts: every pair between them
    every = {**{(i, j): _pair(i, j, 5, status="few_inliers") for i in range(6) for j in range(i + 1, 6)}, **pairs}
    got = pairs_between_parts(7, every, ViewGraphConfig(strong_min_inliers=30), active=[0, 1, 2, 3, 4, 5])
    parts = [{0, 1, 2}, {3, 4}, {5}]
    expect = [(i, j) for i in range(6) for j in range(i + 1, 6) if not any(i in p and j in p for p in parts)]
    assert got == expect
    whole = _pairs(_pair(0, 1, 50), _pair(1, 2, 40))
    assert pairs_between_parts(3, whole, ViewGraphConfig(strong_min_inliers=30)) == []


def test_pairs_between_parts_does_not_trust_a_weak_single_link():
    from prago_cli.stages.view_graph import pairs_between_parts

    # two triangles joined only by 2-3 (35 inliers); camera 6 hangs on 5-6 (200 inliers)
    pairs = _pairs(_pair(0, 1, 50), _pair(1, 2, 50), _pair(0, 2, 50), _pair(2, 3, 35),
                   _pair(3, 4, 80), _pair(4, 5, 80), _pair(3, 5, 80), _pair(5, 6, 200))
    # every other pair matched too, with too few inliers to count (as exhaustive matching leaves them)
    pairs = {**{(i, j): _pair(i, j, 5, status="few_inliers") for i in range(7) for j in range(i + 1, 7)}, **pairs}
    cfg = ViewGraphConfig(strong_min_inliers=30)

    def between(*parts):
        return [(i, j) for i in range(7) for j in range(i + 1, 7) if not any(i in p and j in p for p in parts)]

    assert pairs_between_parts(7, pairs, cfg) == []
    assert pairs_between_parts(7, pairs, cfg, bridge_min_inliers=60) == between({0, 1, 2}, {3, 4, 5, 6})
    assert pairs_between_parts(7, pairs, cfg, bridge_min_inliers=300) == between({0, 1, 2}, {3, 4, 5}, {6})
    # 2-3 stops being a bridge once a second link (1-4) checks it
    pairs[(1, 4)] = _pair(1, 4, 40)
    assert pairs_between_parts(7, pairs, cfg, bridge_min_inliers=60) == []


def test_an_image_whose_pairs_were_judged_unreliable_says_so():
    pairs = _pairs(_pair(0, 1, 200), _pair(1, 2, 150), _pair(0, 2, 120), _pair(2, 3, 40, status="unreliable"), _pair(1, 3, 30, status="unreliable"))
    g = build_view_graph(4, pairs)
    assert g.components == [[0, 1, 2]]
    assert g.left_out[3].startswith("its pairs that could hold it were judged unreliable (2 by the edge-reliability network; best inliers 40")
