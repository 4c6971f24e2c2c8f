"""Tests of prago_cli.stages.box_association on hand-made boxes and on synthetic scenes with known objects."""

from __future__ import annotations

import numpy as np
import pytest

from prago_cli.stages.box_association import BoxAssociationConfig, associate_boxes, matches_in_box_pairs, points_in_boxes
from prago_cli.types import BoxMatches, ImageBoxes
from synthetic import make_boxes, make_features, make_scene


def _boxes(xs: list[float], instances: list[str | None] | None = None, size: float = 10.0) -> ImageBoxes:
    xyxy = np.array([[x, 0.0, x + size, size] for x in xs]).reshape(-1, 4)
    inst = instances if instances is not None else [None] * len(xs)
    return ImageBoxes(xyxy, np.ones(len(xs)), [None] * len(xs), list(inst))


def _links(pairs: list[tuple[float, float, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints and matches: ``count`` matches from x1 (image 1) to x2 (image 2), all at y = 5."""
    kp1, kp2 = [], []
    for x1, x2, count in pairs:
        kp1 += [[x1, 5.0]] * count
        kp2 += [[x2, 5.0]] * count
    n = len(kp1)
    return np.array(kp1).reshape(-1, 2), np.array(kp2).reshape(-1, 2), np.stack([np.arange(n), np.arange(n)], 1)


# ----------------------------------------------------------------------------------- points_in_boxes


def test_points_in_boxes_edges_included():
    xyxy = np.array([[0.0, 0.0, 10.0, 10.0], [5.0, 5.0, 20.0, 8.0]])
    xy = np.array([[0, 0], [10, 10], [5, 5], [10.0001, 5], [15, 6], [15, 9], [-0.1, 3]], dtype=float)
    got = points_in_boxes(xy, xyxy)
    expected = np.array([[1, 0], [1, 0], [1, 1], [0, 1], [0, 1], [0, 0], [0, 0]], dtype=bool)
    np.testing.assert_array_equal(got, expected)


def test_points_in_boxes_empty_shapes():
    assert points_in_boxes(np.zeros((3, 2)), np.zeros((0, 4))).shape == (3, 0)
    assert points_in_boxes(np.zeros((0, 2)), np.zeros((2, 4))).shape == (0, 2)


def test_points_in_boxes_matches_a_loop(rng):
    xy = rng.uniform(0, 100, (200, 2))
    a = rng.uniform(0, 80, (7, 2))
    xyxy = np.c_[a, a + rng.uniform(1, 30, (7, 2))]
    got = points_in_boxes(xy, xyxy)
    for n in range(len(xy)):
        for k in range(len(xyxy)):
            x0, y0, x1, y1 = xyxy[k]
            assert got[n, k] == (x0 <= xy[n, 0] <= x1 and y0 <= xy[n, 1] <= y1)


# ----------------------------------------------------------------------------------- associate_boxes on a scene


@pytest.fixture(scope="module")
def scene_data():
    rng = np.random.default_rng(21)
    scene = make_scene(rng, n_cams=5, n_points=480, n_objects=6)
    sf = make_features(scene, rng, noise_px=0.5, n_distractors=60)
    boxes, objects = make_boxes(scene, rng, instances=False)
    return scene, sf, boxes, objects


@pytest.mark.parametrize("pair", [(0, 1), (0, 3), (2, 4)])
def test_associate_boxes_recovers_true_correspondence(scene_data, pair):
    scene, sf, boxes, objects = scene_data
    i, j = pair
    rng = np.random.default_rng(i * 10 + j)
    true = sf.gt_matches(i, j)
    n_bad = len(true) // 5  # 20% spurious matches between random keypoints
    bad = np.stack([rng.integers(0, len(sf.features[i]), n_bad), rng.integers(0, len(sf.features[j]), n_bad)], 1)
    matches = np.vstack([true, bad])
    bm = associate_boxes(sf.features[i].keypoints, sf.features[j].keypoints, matches, boxes[i], boxes[j])
    assert bm.source == "features"
    expected = sorted(
        (a, int(np.flatnonzero(objects[j] == o)[0])) for a, o in enumerate(objects[i]) if o in set(objects[j].tolist())
    )
    assert len(expected) >= 4
    assert bm.pairs.tolist() == [list(p) for p in expected]
    assert bm.pairs.dtype == np.int64 and np.all(np.diff(bm.pairs[:, 0]) > 0)
    # the support counts matches inside both boxes
    for (a, b), s in zip(bm.pairs, bm.support):
        in_a = points_in_boxes(sf.features[i].keypoints[matches[:, 0]], boxes[i].xyxy[[a]])[:, 0]
        in_b = points_in_boxes(sf.features[j].keypoints[matches[:, 1]], boxes[j].xyxy[[b]])[:, 0]
        assert s == int(np.sum(in_a & in_b)) and s >= 3


def test_associate_boxes_one_to_one(scene_data):
    _, sf, boxes, _ = scene_data
    matches = sf.gt_matches(1, 2)
    bm = associate_boxes(sf.features[1].keypoints, sf.features[2].keypoints, matches, boxes[1], boxes[2])
    assert len(set(bm.pairs[:, 0].tolist())) == len(bm) == len(set(bm.pairs[:, 1].tolist()))


def test_declared_instances_override_features():
    # every feature match says box 0 <-> box 1, but box 0 and box 0 share a declared instance
    b1 = _boxes([0, 20], ["cup", None])
    b2 = _boxes([0, 20], ["cup", None])
    kp1, kp2, m = _links([(5, 25, 12)])
    bm = associate_boxes(kp1, kp2, m, b1, b2)
    assert bm.source == "instances"
    assert bm.pairs.tolist() == [[0, 0]]
    # without instances the features decide
    bm = associate_boxes(kp1, kp2, m, b1, b2, BoxAssociationConfig(use_instances=False))
    assert bm.source == "features" and bm.pairs.tolist() == [[0, 1]]
    np.testing.assert_array_equal(bm.support, [12])


def test_declared_instances_without_any_matches():
    b1 = _boxes([0, 20, 40], ["a", "b", None])
    b2 = _boxes([40, 0, 20], ["b", None, "a"])
    bm = associate_boxes(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2), np.int64), b1, b2)
    assert bm.source == "instances"
    assert bm.pairs.tolist() == [[0, 2], [1, 0]]


def test_instances_and_features_combine():
    b1 = _boxes([0, 20, 40], ["a", None, None])
    b2 = _boxes([0, 20, 40], ["a", None, None])
    kp1, kp2, m = _links([(25, 45, 8), (45, 25, 8)])
    bm = associate_boxes(kp1, kp2, m, b1, b2)
    assert bm.pairs.tolist() == [[0, 0], [1, 2], [2, 1]]
    assert bm.source == "instances"


def test_declared_instances_survive_min_score_zero():
    b1 = _boxes([0, 20], ["cup", None])
    b2 = _boxes([0, 20, 40], [None, "cup", None])
    kp1, kp2, m = _links([(5, 5, 10), (25, 45, 10)])  # box 0 of image 1 has feature support with box 0 of image 2
    bm = associate_boxes(kp1, kp2, m, b1, b2, BoxAssociationConfig(min_score=0.0))
    assert [0, 1] in bm.pairs.tolist()


def test_min_support():
    b1, b2 = _boxes([0]), _boxes([0])
    kp1, kp2, m = _links([(5, 5, 2)])
    assert len(associate_boxes(kp1, kp2, m, b1, b2)) == 0  # default min_support 3
    bm = associate_boxes(kp1, kp2, m, b1, b2, BoxAssociationConfig(min_support=2))
    assert bm.pairs.tolist() == [[0, 0]] and bm.support.tolist() == [2]


def test_min_score():
    # A: 4 matches to C, 60 to D; B: 60 to D. The assignment gives B-D and A-C, A-C scoring 4/sqrt(64*4) = 0.25
    b1 = _boxes([0, 20])
    b2 = _boxes([0, 20])
    kp1, kp2, m = _links([(5, 5, 4), (5, 25, 60), (25, 25, 60)])
    bm = associate_boxes(kp1, kp2, m, b1, b2, BoxAssociationConfig(min_score=0.2))
    assert bm.pairs.tolist() == [[0, 0], [1, 1]]
    bm = associate_boxes(kp1, kp2, m, b1, b2, BoxAssociationConfig(min_score=0.3))
    assert bm.pairs.tolist() == [[1, 1]]
    np.testing.assert_array_equal(bm.support, [60])


def test_no_boxes_gives_empty():
    kp1, kp2, m = _links([(5, 5, 10)])
    bm = associate_boxes(kp1, kp2, m, ImageBoxes.empty(), _boxes([0]))
    assert len(bm) == 0 and bm.pairs.shape == (0, 2)
    bm = associate_boxes(kp1, kp2, m, _boxes([0]), ImageBoxes.empty())
    assert len(bm) == 0


# ----------------------------------------------------------------------------------- matches_in_box_pairs


def test_matches_in_box_pairs():
    b1 = _boxes([0, 20, 40])
    b2 = _boxes([0, 20, 40])
    kp1, kp2, m = _links([(5, 5, 2), (25, 45, 3), (45, 45, 1), (100, 5, 2), (5, 25, 1)])
    bm = BoxMatches(pairs=np.array([[0, 0], [1, 2]]), support=np.array([2, 3]))
    mask = matches_in_box_pairs(kp1, kp2, m, b1, b2, bm)
    np.testing.assert_array_equal(mask, [True, True, True, True, True, False, False, False, False])
    assert not matches_in_box_pairs(kp1, kp2, m, b1, b2, BoxMatches.empty()).any()
    assert matches_in_box_pairs(kp1, kp2, m[:0], b1, b2, bm).shape == (0,)


def test_matches_in_box_pairs_on_a_scene(scene_data):
    _, sf, boxes, _ = scene_data
    i, j = 0, 2
    matches = np.vstack([sf.gt_matches(i, j), np.stack([np.arange(40), np.arange(40)], 1)])
    bm = associate_boxes(sf.features[i].keypoints, sf.features[j].keypoints, matches, boxes[i], boxes[j])
    mask = matches_in_box_pairs(sf.features[i].keypoints, sf.features[j].keypoints, matches, boxes[i], boxes[j], bm)
    # every true, exact match lies in its object's box in both views, and those boxes are matched
    true = sf.is_true_match(i, j, matches)
    assert mask[true].all()
    in_pair = np.zeros(len(matches), bool)
    for a, b in bm.pairs:
        in_pair |= (
            points_in_boxes(sf.features[i].keypoints[matches[:, 0]], boxes[i].xyxy[[a]])[:, 0]
            & points_in_boxes(sf.features[j].keypoints[matches[:, 1]], boxes[j].xyxy[[b]])[:, 0]
        )
    np.testing.assert_array_equal(mask, in_pair)


def test_max_weight_assignment_reaches_linear_sum_assignments_optimum():
    """The assignment without scipy.optimize (not imported by prago run) has the same optimal total, one pair per row
    and column, min(K1, K2) pairs, rows in order."""
    from scipy.optimize import linear_sum_assignment

    from prago_cli.stages.box_association import max_weight_assignment

    rng = np.random.default_rng(0)
    for _ in range(500):
        k1, k2 = rng.integers(1, 30, 2)
        support = rng.poisson(rng.uniform(0.1, 3), (k1, k2)) * (rng.random((k1, k2)) < 0.3)
        score = support / np.sqrt(np.maximum(support.sum(1, keepdims=True), 1) * np.maximum(support.sum(0, keepdims=True), 1))
        r1, c1 = linear_sum_assignment(-score)
        r2, c2 = max_weight_assignment(score)
        assert abs(score[r1, c1].sum() - score[r2, c2].sum()) < 1e-9
        assert len(r2) == min(k1, k2) and list(r2) == sorted(set(r2)) and len(set(c2)) == len(c2)
    assert [len(a) for a in max_weight_assignment(np.zeros((0, 4)))] == [0, 0]
