"""``--features auto`` on the shipped example: the affine pass (features' upgrade and re-matching, the
pipeline's choice of pairs and of the better estimate), checked against the example's ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prago_cli.config import RunConfig
from prago_cli.evaluation import load_poses
from prago_cli.stages.features import extract_features, match_all_pairs, match_upgraded_pairs, upgrade_features
from prago_cli.geometry.rigid import Rigid3
from prago_cli.io.boxes import load_boxes
from prago_cli.io.cameras import CamerasConfig, resolve_cameras
from prago_cli.io.images import list_images
from prago_cli.pipeline import _affine_pass, _better, _Timer
from prago_cli.stages.two_view import estimate_all_pairs, normalise_keypoints
from prago_cli.types import BoxMatches, PairGeometry

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office"


@pytest.fixture(scope="module")
def example():
    cfg = RunConfig(cameras=CamerasConfig(camera_model="PINHOLE", camera_params=(535.4, 539.2, 320.1, 247.6)))
    cfg = cfg.replace(features={"method": "auto"})
    images = list_images(EXAMPLE / "images")
    boxes_by_index, _ = load_boxes(EXAMPLE / "boxes.json", images, cfg.boxes)
    boxes = [boxes_by_index[k] for k in range(len(images))]
    cameras, _ = resolve_cameras(images, cfg.cameras)
    features = extract_features(images, cfg.features)
    matches = match_all_pairs(features, cfg.matching)
    pairs = estimate_all_pairs(cameras, features, matches, boxes, cfg.two_view, cfg.box_association, seed=cfg.seed)
    gt = load_poses(EXAMPLE / "gt")
    return cfg, images, boxes, cameras, features, matches, pairs, gt


def _gt_consistent(example, i, j, m, max_px=3.0) -> float:
    """Share of matches ``m`` of pair (i, j) within ``max_px`` (Sampson) of the true epipolar geometry."""
    _, images, _, cameras, features, _, _, gt = example
    rel = gt[images[j].name] * gt[images[i].name].inverse()
    t = rel.t / np.linalg.norm(rel.t)
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ rel.R
    x1 = np.c_[normalise_keypoints(cameras[i], features[i].keypoints[m[:, 0]]), np.ones(len(m))]
    x2 = np.c_[normalise_keypoints(cameras[j], features[j].keypoints[m[:, 1]]), np.ones(len(m))]
    Ex1, Etx2 = x1 @ E.T, x2 @ E
    err = np.abs(np.sum(x2 * Ex1, 1)) / np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return float(np.mean(err * cameras[i].mean_focal < max_px))


def test_upgraded_matches_are_union_indices_that_fit_the_truth(example):
    """The asift matches of a pair, mapped to the union keypoints, agree with the true geometry (a wrong
    index map would not), and the SIFT keypoints keep their indices."""
    cfg, images, _, _, features, matches, _, _ = example
    i, j = 4, 7  # 36 SIFT matches, 20 of them true
    ups = upgrade_features([images[i], images[j]], [features[i], features[j]], cfg.features)
    for u, f in zip(ups, (features[i], features[j])):
        np.testing.assert_array_equal(u.union.keypoints[: len(f)], f.keypoints)
        assert len(u.union) > len(f) and len(u.to_union) == len(u.affine)
    new = match_upgraded_pairs({i: ups[0], j: ups[1]}, [(i, j)], cfg.matching)[(i, j)]
    assert new[:, 0].max() < len(ups[0].union) and new[:, 1].max() < len(ups[1].union)
    union = list(features)
    union[i], union[j] = ups[0].union, ups[1].union
    share = _gt_consistent((*example[:4], union, *example[5:]), i, j, new)
    true_sift = _gt_consistent(example, i, j, matches[(i, j)]) * len(matches[(i, j)])
    assert share > 0.6 and share * len(new) > 1.5 * true_sift, (len(new), share, true_sift)


def test_affine_pass_takes_the_pairs_between_parts_and_keeps_the_rest(example):
    cfg, images, boxes, cameras, features, matches, pairs, _ = example
    # every pair is below the strong tier here, so every pair is between parts; the cap keeps 6
    cfg = cfg.replace(view_graph={"strong_min_inliers": 10**6}, features={"affine_max_pairs": 6})
    new_feats, new_matches, new_pairs, stats = _affine_pass(images, cameras, boxes, features, matches, pairs,
                                                            list(range(len(images))), cfg, _Timer(None), None)
    chosen = sorted(sorted(pairs, key=lambda p: (-len(matches[p]), p))[:6])
    assert stats["pairs"] == 6 and stats["images"] == len({k for p in chosen for k in p})
    for k, f in enumerate(features):
        np.testing.assert_array_equal(new_feats[k].keypoints[: len(f)], f.keypoints)
        assert (len(new_feats[k]) > len(f)) == any(k in p for p in chosen)
    replaced = [p for p in pairs if new_pairs[p] is not pairs[p]]
    assert set(replaced) <= set(chosen) and len(replaced) == stats["pairs_improved"]
    for p in pairs:
        if p not in replaced:
            assert new_matches[p] is matches[p]
        else:
            assert _better(new_pairs[p], pairs[p], cfg.view_graph.strong_min_inliers)
    # the pass's answer is deterministic
    again = _affine_pass(images, cameras, boxes, features, matches, pairs, list(range(len(images))), cfg, _Timer(None), None)
    assert again[3] == stats and all(np.array_equal(again[1][p], new_matches[p]) for p in pairs)


def test_affine_max_images_bounds_the_images_of_the_pass(example):
    from prago_cli.pipeline import affine_pass_pairs

    cfg, images, _, _, _, matches, pairs, _ = example
    cfg = cfg.replace(view_graph={"strong_min_inliers": 10**6})  # every pair lies between parts
    active = list(range(len(images)))
    unbounded = affine_pass_pairs(len(images), matches, pairs, active, cfg)
    assert len({k for p in unbounded for k in p}) == len(images)
    ranked = sorted(pairs, key=lambda p: (-len(matches[p]), p))
    for cap in (2, 3, 5):
        got = affine_pass_pairs(len(images), matches, pairs, active, cfg.replace(features={"affine_max_images": cap}))
        held = {k for p in got for k in p}
        assert got and len(held) <= cap and got == sorted(got)
        assert ranked[0] in got  # the best-supported pair first
        # greedy in rank order: every pair left out would have added an image beyond the bound
        assert all(len(held | set(p)) > cap for p in ranked if p not in got)
    assert affine_pass_pairs(len(images), matches, pairs, active, cfg.replace(features={"affine_max_images": len(images)})) == unbounded


def test_affine_pass_does_nothing_when_the_strong_pairs_hold_every_image(example):
    cfg, images, boxes, cameras, features, matches, pairs, _ = example
    cfg = cfg.replace(view_graph={"strong_min_inliers": 1})
    got = _affine_pass(images, cameras, boxes, features, matches, pairs, list(range(len(images))), cfg, _Timer(None), None)
    assert got[3] == {"pairs": 0, "images": 0, "pairs_improved": 0} and got[2] is pairs and got[0] is features


def _geom(status: str, inliers: int) -> PairGeometry:
    g = PairGeometry(0, 1, 100, BoxMatches.empty(), status, Rigid3(np.eye(3), np.array([1.0, 0, 0])))
    g.num_inliers = inliers
    return g


def test_better_prefers_a_candidate_then_more_inliers_and_keeps_strong_edges():
    assert _better(_geom("ok", 20), _geom("few_inliers", 40), 30)
    assert _better(_geom("few_inliers", 8), _geom("few_boxes", 0), 30)
    assert _better(_geom("ok", 29), _geom("ok", 28), 30) and not _better(_geom("ok", 28), _geom("ok", 28), 30)
    assert not _better(_geom("few_boxes", 0), _geom("ransac_failed", 0), 30)
    assert not _better(_geom("ok", 90), _geom("ok", 30), 30)  # a strong first estimate stays


def test_better_asks_the_affine_min_gain():
    # ethiopianHead:30's wrong promotion: 13 inliers (few_inliers) -> 15 (a candidate edge)
    assert _better(_geom("ok", 15), _geom("few_inliers", 13), 30)  # without the gain rule
    assert not _better(_geom("ok", 15), _geom("few_inliers", 13), 30, 1.3)  # 15 < ceil(16.9)
    assert _better(_geom("ok", 17), _geom("few_inliers", 13), 30, 1.3)
    assert _better(_geom("ok", 15), _geom("few_inliers", 9), 30, 1.3)  # TUM g010's good promotion, 9 -> 15
    assert _better(_geom("few_inliers", 8), _geom("few_boxes", 0), 30, 1.3)  # nothing before: any gain
    assert not _better(_geom("ok", 20), _geom("few_inliers", 40), 30, 1.3)  # a candidate with fewer inliers no longer wins
